"""The core never imports Blender: import every core module with bpy made unimportable."""
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BLENDER_MODULES = ("bpy", "mathutils", "bpy_extras", "bmesh", "gpu", "blf")

PROBE = r"""
import importlib, pkgutil, sys
BLOCKED = set(sys.argv[1].split(","))

class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError("core imported Blender module " + name)
        return None

sys.meta_path.insert(0, Refuse())
import core
names = ["core"] + [m.name for m in pkgutil.walk_packages(core.__path__, "core.")]
for name in names:
    importlib.import_module(name)
print(len(names))
"""


def core_modules():
    return sorted(p for p in (ROOT / "core").rglob("*.py"))


def test_every_core_module_imports_without_blender():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", PROBE, ",".join(BLENDER_MODULES)], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.strip().splitlines()[-1]) == len(core_modules())


def test_no_core_source_mentions_a_blender_import():
    pattern = re.compile(r"^\s*(import|from)\s+(%s)\b" % "|".join(BLENDER_MODULES), re.M)
    offenders = [str(p.relative_to(ROOT)) for p in core_modules() if pattern.search(p.read_text(encoding="utf-8"))]
    assert offenders == []
