"""The training core: cameras, 3D Bézier paths, rasterizer, Gaussians, guidance, visibility,
trainer and export. Plain torch + numpy (+ trimesh); it never imports bpy."""
