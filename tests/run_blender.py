"""Run the whole pytest suite inside a real Blender.

    blender -b --factory-startup --python tests/run_blender.py [-- PYTEST_ARGS...]

Blender's bundled Python must be able to import the requirements (pytest, torch, trimesh,
...): install them into it (``<blender python> -m pip install -r requirements-dev.txt``, bpy
excluded) or point ``PYTHONPATH`` at a Python 3.11 site-packages that has them (Blender
4.2-5.0 ship Python 3.11). The repository root goes on ``sys.path`` first, pytest runs on
``tests/`` with the repository's ``pytest.ini``, and Blender exits with pytest's exit code.
Arguments after ``--`` go to pytest, e.g. ``-- tests/blender -x -q``.

The same file also runs with the ``bpy`` module (``.venv/bin/python tests/run_blender.py``).
"""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main() -> int:
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    if "--" in sys.argv:
        argv = sys.argv[sys.argv.index("--") + 1:]
    else:  # inside Blender sys.argv holds Blender's own options; with the bpy module, ours
        argv = [] if "bpy" in sys.modules else sys.argv[1:]
    import pytest

    os.chdir(ROOT)
    args = ["-c", os.path.join(ROOT, "pytest.ini"), "--rootdir", ROOT]
    return int(pytest.main(args + (argv or [os.path.join(ROOT, "tests")])))


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)
