"""bpy adapters between Blender data and the core: reading meshes, splats and cameras
(scene.read), writing curves (scene.curves) and the Gaussians point cloud (scene.points),
storing the importance field in the .blend (scene.store), and the view-dependent visibility
driver (scene.driver). Only numpy is imported at module load; torch lazily."""
