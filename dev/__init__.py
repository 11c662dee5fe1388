"""What the entry points in ``scripts/`` and ``bench/`` share, none of it an entry point and
none of it shipped: the sample meshes and cases (``meshes``, ``sculpts``, ``cases``), a
result written as a .blend (``blend``), progress lines (``progress``), Blender's Line Art set
up for comparison (``lineart``), the development extension (``extension_dev``) and leaving a
bpy process (``bpy_exit``). It imports ``core`` (and bpy where a mesh or a .blend needs
Blender); the add-on never imports it."""
