"""A result as a .blend through the add-on's scene writers (the bpy module): the curves, the
Gaussians' point cloud and the source mesh, stored so the saved file's driver works."""
from __future__ import annotations

import sys
from pathlib import Path

import trimesh

ROOT = Path(__file__).resolve().parents[1]


def write_blend(path: Path, artifact, gaussians, mesh: trimesh.Trimesh) -> str | None:
    """The result, its Gaussians and the source ``mesh`` (original frame; None for a splat) as
    a .blend, through the add-on's scene writers; returns None, or the reason when that is
    impossible."""
    try:
        import importlib.util

        import bpy

        spec = importlib.util.spec_from_file_location("dream3dvg", ROOT / "__init__.py",
                                                      submodule_search_locations=[str(ROOT)])
        addon = importlib.util.module_from_spec(spec)
        sys.modules["dream3dvg"] = addon
        spec.loader.exec_module(addon)
        from dream3dvg.scene.curves import write_curves
        from dream3dvg.scene.points import write_points
        from dream3dvg.scene.store import store_artifact

        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon.register()
        # The source mesh and the Gaussians first: storing the artifact makes the mesh the
        # occluder of the saved file's visibility driver.
        if mesh is not None:  # a splat has none: its point cloud is its source
            source = bpy.data.meshes.new("Dream3DVG demo source")
            source.from_pydata(mesh.vertices.tolist(), [], mesh.faces.tolist())
            bpy.context.scene.collection.objects.link(bpy.data.objects.new("Dream3DVG demo source", source))
        write_points("Dream3DVG demo gaussians", gaussians, artifact.transform)
        obj = write_curves("Dream3DVG demo", artifact.art, artifact.transform)
        # A splat's occluder is its point cloud (the store's fallback without a source).
        source = {"source_name": "Dream3DVG demo source"} if mesh is not None else {}
        store_artifact(obj, artifact, options={**source, "points_name": "Dream3DVG demo gaussians"})
        bpy.ops.wm.save_as_mainfile(filepath=str(path.resolve()))
        return None
    except Exception as exc:  # the .blend is an extra: report why and keep the other outputs
        return f"{type(exc).__name__}: {exc}"
