"""The training core, grouped by the method's parts: ``vector`` (3D Bézier paths, rasteriser,
SVG), ``gaussians`` (the 3DGS branch), ``guidance`` (target images and depth), ``visibility``
(importance field, depth rules, the contour layer) and ``training`` (the joint optimisation,
artifacts, measures, the test-view report), over a few shared modules (``camera``,
``device``, ``files``, ``meshfile``, ``parallel_views``, ``weights``) that import none of them. Plain torch +
numpy (+ trimesh); it never imports bpy."""
