"""Run one generation without a UI and save the .blend.

    blender -b file.blend --python scripts/generate_headless.py -- --mesh Suzanne --steps 20 --out out.blend
    .venv/bin/python scripts/generate_headless.py --mesh Suzanne --steps 20 --out out.blend

The second form uses the ``bpy`` module from PyPI (``--open file.blend`` loads a file
first). When the named mesh is not in the file and the name is "Suzanne", a monkey is
added, so both forms work from nothing. The add-on is used as installed when Blender has it
enabled, otherwise this source tree is enabled as a temporary extension. Prints one JSON
line with the outcome; exits non-zero when the generation fails or is refused.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Dream3DVG headless generation")
    p.add_argument("--open", default=None, help="a .blend to open first (bpy module)")
    p.add_argument("--mesh", default="Suzanne", help="mesh object to draw")
    p.add_argument("--style", choices=("sketch", "icon"), default="sketch")
    p.add_argument("--paths", type=int, default=32)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--resolution", type=int, default=224)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("AUTO", "CPU", "CUDA", "MPS"), default="AUTO")
    p.add_argument("--out", required=True, help="where to save the .blend")
    return p.parse_args(argv)


def script_args() -> list[str]:
    """Our arguments: after '--' inside Blender, all of them with the bpy module."""
    if "--" in sys.argv:
        return sys.argv[sys.argv.index("--") + 1:]
    return [] if "bpy" in sys.modules else sys.argv[1:]


def ensure_addon():
    """The add-on's DevExtension when this tree had to be enabled, else None."""
    import bpy

    if hasattr(bpy.types, "DREAM3DVG_OT_generate"):
        return None
    sys.path.insert(0, HERE)
    from extension_dev import DevExtension

    ext = DevExtension(repo_module="dream3dvg_headless")
    ext.enable()
    return ext


def main(argv: list[str] | None = None) -> int:
    args = parse_args(script_args() if argv is None else argv)
    import bpy

    if args.open:
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.open))
    ext = ensure_addon()
    try:
        return generate(args, ext.module_name if ext else _installed_name())
    finally:
        if ext is not None:
            ext.close()


def generate(args, addon_name: str) -> int:
    import bpy

    obj = bpy.data.objects.get(args.mesh)
    if obj is None and args.mesh == "Suzanne":
        bpy.ops.mesh.primitive_monkey_add()
        obj = bpy.context.active_object
        obj.name = "Suzanne"
    if obj is None:
        print(json.dumps({"ok": False, "error": f"no object named {args.mesh!r}"}))
        return 2
    settings = bpy.context.scene.dream3dvg
    settings.source, settings.mesh_object = "MESH", obj
    settings.style, settings.n_paths, settings.steps = args.style, args.paths, args.steps
    settings.resolution, settings.seed = args.resolution, args.seed
    addon = bpy.context.preferences.addons.get(addon_name)
    if addon is not None:
        addon.preferences.device = args.device
    t0 = time.perf_counter()
    try:
        bpy.ops.dream3dvg.generate()
    except RuntimeError as ex:  # the operator's error report
        print(json.dumps({"ok": False, "error": str(ex).strip()}))
        return 1
    out = os.path.abspath(args.out)
    bpy.ops.wm.save_as_mainfile(filepath=out)
    result = bpy.data.objects.get(settings.result_name)
    print(json.dumps({"ok": True, "out": out, "object": settings.result_name,
                      "splines": len(result.data.splines) if result else 0,
                      "status": settings.status, "seconds": round(time.perf_counter() - t0, 2)}))
    return 0


def _installed_name() -> str:
    import bpy

    return next((a.module for a in bpy.context.preferences.addons if a.module.endswith(".dream3dvg")), "")


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    from bpy_exit import leave

    leave(main())
