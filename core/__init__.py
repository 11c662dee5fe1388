"""The training core: cameras, 3D Bézier paths, rasterizer, Gaussians, guidance, visibility,
trainer, SVG and artifact files. Plain torch + numpy (+ trimesh); it never imports bpy."""
