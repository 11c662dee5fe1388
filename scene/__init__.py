"""bpy adapters between Blender data and the core: the guidance sources (scene.sources,
reading meshes, splats and cameras through scene.read), the result's objects (scene.curves,
scene.points, scene.contours, scene.materials, scene.objects), what a result keeps in the
.blend (scene.result_settings, scene.store), and the view-dependent visibility driver
(scene.driver, scene.bake). Only numpy is imported at module load; torch lazily."""
