"""Build the extension zip exactly as ``blender --command extension build`` does.

    python scripts/build_extension.py [--output-dir dist] [--blender /path/to/blender]

Blender's own packager (``addons_core/bl_pkg/cli/blender_ext.py``, shipped with Blender and
with the ``bpy`` module from PyPI) does the work, with the same valid-tags file that
``blender --command extension build`` passes, so the manifest is validated strictly and the
``[build]`` rules (``paths`` / ``paths_exclude_pattern``) are honoured to the letter. The
result is ``<output-dir>/dream3dvg-<version>.zip`` with the files at the zip root.

Where the packager comes from, first match wins: ``--blender`` (run that Blender binary's
``--command extension build``), the ``bpy`` module importable by this Python (its bundled
scripts), or a running Blender (``bpy.utils.system_resource``).
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CLI_RELATIVE = os.path.join("addons_core", "bl_pkg", "cli", "blender_ext.py")
TAGS_RELATIVE = os.path.join("modules", "_bpy_internal", "extensions", "tags.py")

# Runs the packager the way Blender's `cli_extension_handler` does: valid tags overridden
# with the file Blender ships, `args_internal=False`.
_BOOTSTRAP = """
import importlib.util, sys
cli, tags = sys.argv[1], sys.argv[2]
spec = importlib.util.spec_from_file_location("blender_ext", cli)
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
mod.ARG_DEFAULTS_OVERRIDE.build_valid_tags = tags
sys.exit(mod.main(sys.argv[3:], args_internal=False, prog="blender --command extension"))
"""


class BuildError(RuntimeError):
    """The packager could not be found or refused the manifest / the files."""


def manifest(root: Path = ROOT) -> dict:
    with open(root / "blender_manifest.toml", "rb") as fh:
        return tomllib.load(fh)


def zip_name(root: Path = ROOT) -> str:
    data = manifest(root)
    return f"{data['id']}-{data['version']}.zip"


def find_scripts_dir() -> Path | None:
    """Blender's ``scripts`` directory from the bpy module on sys.path or a running Blender."""
    spec = importlib.util.find_spec("bpy")
    if spec is None:
        return None
    if spec.origin and spec.origin not in ("built-in", "frozen") and spec.submodule_search_locations:
        for location in spec.submodule_search_locations:
            hits = sorted(glob.glob(os.path.join(location, "*", "scripts", CLI_RELATIVE)))
            if hits:
                return Path(hits[-1]).parents[3]
    if "bpy" in sys.modules and hasattr(sys.modules["bpy"], "utils"):  # inside Blender
        return Path(sys.modules["bpy"].utils.system_resource("SCRIPTS"))
    return None


def build(output_dir: Path | str | None = None, blender: str | None = None, root: Path = ROOT) -> Path:
    """Build the zip into ``output_dir`` (default ``<root>/dist``) and return its path."""
    out = Path(output_dir) if output_dir else root / "dist"
    out.mkdir(parents=True, exist_ok=True)
    args = ["build", "--source-dir", str(root), "--output-dir", str(out)]
    if blender:
        cmd = [blender, "--factory-startup", "--command", "extension", *args]
    else:
        scripts = find_scripts_dir()
        if scripts is None or not (scripts / CLI_RELATIVE).is_file():
            raise BuildError("Blender's extension packager not found: install the bpy module "
                             "(requirements-dev.txt) or pass --blender /path/to/blender")
        cmd = [sys.executable, "-c", _BOOTSTRAP, str(scripts / CLI_RELATIVE), str(scripts / TAGS_RELATIVE), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    target = out / zip_name(root)
    if proc.returncode != 0 or not target.is_file():
        raise BuildError(f"extension build failed ({proc.returncode}):\n{proc.stdout}{proc.stderr}")
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", default=None, help="where the zip goes (default: dist/)")
    parser.add_argument("--blender", default=None, help="a Blender binary to build with instead")
    args = parser.parse_args(argv)
    try:
        path = build(args.output_dir, args.blender)
    except BuildError as ex:
        print(ex, file=sys.stderr)
        return 1
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
