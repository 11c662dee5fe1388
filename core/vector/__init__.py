"""The vector branch: 3D cubic Bézier paths and everything drawn from them.

``paths`` (VectorArt), ``bezier`` (Blender's handle layout, Coons fills), ``raster`` (the
differentiable rasteriser), ``svg`` (SVG export), ``pencil`` (Grease Pencil polylines),
``icons`` and ``palette`` (icon init, shape term, flat colours), ``losses`` and the
``networks`` they may use, ``surface_lift`` and ``surface_binding`` (strokes placed on and
bound to a surface).

May import: the shared utilities at the top of ``core`` (camera, device, files, weights).
"""
