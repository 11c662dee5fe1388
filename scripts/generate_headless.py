"""Run one generation without a UI and save the .blend.

    blender -b file.blend --python scripts/generate_headless.py -- --mesh Suzanne --steps 20 --out out.blend
    .venv/bin/python scripts/generate_headless.py --mesh Suzanne --steps 20 --out out.blend

The second form uses the ``bpy`` module from PyPI (``--open file.blend`` loads a file
first). ``--mesh`` names a mesh object, or a mesh file (any format trimesh reads; ``--up Y``
for Y-up files such as most OBJ) to add. When the named mesh is not in the file and the name
is "Suzanne", a monkey is added, so both forms work from nothing. The add-on is used as
installed when Blender has it enabled, otherwise this source tree is enabled as a temporary
extension. Prints one JSON line with the outcome and the settings used; exits 2 when the
input is refused (before any work; a value the add-on's setting would clamp is refused, not
clamped) and 1 when the generation or the save fails. A result that could not be saved is
kept as an artifact (.npz) next to ``--out`` or in the temporary folder, named in the line.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The scene setting each numeric flag sets.
SETTING_OF = {"paths": "n_paths", "steps": "steps", "resolution": "resolution", "seed": "seed"}


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Dream3DVG headless generation")
    p.add_argument("--open", default=None, help="a .blend to open first (bpy module)")
    p.add_argument("--mesh", default="Suzanne", help="mesh object to draw, or a mesh file to add")
    p.add_argument("--up", choices=("Z", "Y"), default="Z", help="up axis of a --mesh file")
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
    sys.path.insert(0, ROOT)
    from dev.extension_dev import DevExtension

    ext = DevExtension(repo_module="dream3dvg_headless")
    ext.enable()
    return ext


def report(**outcome) -> None:
    """The one JSON line the script promises."""
    print(json.dumps(outcome), flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(script_args() if argv is None else argv)
    import bpy

    if args.open:
        try:
            bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.open))
        except RuntimeError as ex:  # missing, truncated or not a .blend: Blender's own message
            report(ok=False, error=f"cannot open {args.open}: {str(ex).strip()}")
            return 2
    ext = ensure_addon()
    try:
        return generate(args, ext.module_name if ext else _installed_name())
    finally:
        if ext is not None:
            ext.close()


def addon_module(addon_name: str, name: str):
    """A module of the add-on (``core.files``, ...) as Blender loaded it."""
    return importlib.import_module(f"{addon_name}.{name}")


def mesh_object(args, addon_name: str):
    """The object to draw: ``--mesh`` as a file (added to the scene), else by name; None if
    there is none. Raises ValueError for a mesh file that cannot be drawn."""
    import bpy

    if os.path.isdir(args.mesh):
        raise ValueError(f"--mesh {args.mesh} is a folder, not a mesh file or an object's name")
    if os.path.isfile(args.mesh):
        mesh = addon_module(addon_name, "core.meshfile").load_mesh_file(args.mesh, args.up)
        name = os.path.splitext(os.path.basename(args.mesh))[0]
        data = bpy.data.meshes.new(name)
        data.from_pydata(mesh.vertices.tolist(), [], mesh.faces.tolist())
        obj = bpy.data.objects.new(name, data)
        bpy.context.scene.collection.objects.link(obj)
        return obj
    obj = bpy.data.objects.get(args.mesh)
    if obj is None and args.mesh == "Suzanne":
        bpy.ops.mesh.primitive_monkey_add()
        obj = bpy.context.active_object
        obj.name = "Suzanne"
    return obj


def keep_result(out: str, addon_name: str) -> str | None:
    """Save the last generation's artifact next to ``out``, else in the temporary folder;
    returns where, or None when neither could be written."""
    artifact = addon_module(addon_name, "operators.generate").current_job().artifact
    save_artifact = addon_module(addon_name, "core.training.artifact").save_artifact
    stem = os.path.splitext(os.path.basename(out))[0] + ".npz"
    for folder in (os.path.dirname(out), tempfile.gettempdir()):
        try:
            return str(save_artifact(os.path.join(folder, stem), artifact))
        except OSError:
            continue
    return None


def check_ranges(settings, args) -> None:
    """ValueError naming the flag whose value its scene setting would clamp (Blender clamps
    silently: ``--resolution 8`` would train at 32)."""
    for flag, name in SETTING_OF.items():
        rna, value = settings.bl_rna.properties[name], getattr(args, flag)
        if not rna.hard_min <= value <= rna.hard_max:
            raise ValueError(f"--{flag} must be in [{rna.hard_min}, {rna.hard_max}] (the {rna.name} setting), "
                             f"got {value}")


def generate(args, addon_name: str) -> int:
    import bpy

    out = os.path.abspath(args.out)
    settings = bpy.context.scene.dream3dvg
    try:
        addon_module(addon_name, "core.files").check_writable(out, ".blend output")
        check_ranges(settings, args)
        obj = mesh_object(args, addon_name)
    except ValueError as ex:
        report(ok=False, error=str(ex))
        return 2
    if obj is None:
        report(ok=False, error=f"no object named {args.mesh!r}")
        return 2
    settings.source, settings.mesh_object, settings.style = "MESH", obj, args.style
    for flag, name in SETTING_OF.items():
        setattr(settings, name, getattr(args, flag))
    addon = bpy.context.preferences.addons.get(addon_name)
    if addon is not None:
        addon.preferences.device = args.device
    t0 = time.perf_counter()
    try:
        bpy.ops.dream3dvg.generate()
    except RuntimeError as ex:  # the operator's error report
        report(ok=False, error=str(ex).strip())
        return 1
    try:
        bpy.ops.wm.save_as_mainfile(filepath=out)
    except RuntimeError as ex:  # the result exists only in memory now: keep it
        kept = keep_result(out, addon_name)
        report(ok=False, error=f"cannot save {out}: {str(ex).strip()}", kept=kept,
               note=f"the result is kept as the artifact {kept}" if kept else "the result could not be kept")
        return 1
    result = bpy.data.objects.get(settings.result_name)
    used = {"style": settings.style, **{flag: getattr(settings, name) for flag, name in SETTING_OF.items()},
            "device": args.device}
    report(ok=True, out=out, object=settings.result_name, splines=len(result.data.splines) if result else 0,
           status=settings.status, settings=used, seconds=round(time.perf_counter() - t0, 2))
    return 0


def _installed_name() -> str:
    import bpy

    return next((a.module for a in bpy.context.preferences.addons if a.module.endswith(".dream3dvg")), "")


if __name__ == "__main__":
    sys.path.insert(0, ROOT)
    from dev.bpy_exit import leave

    leave(main())
