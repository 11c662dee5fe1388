"""One SVG drawing of a whole scene per frame, headless: a .blend in, SVGs out.

    blender -b FILE.blend --python scripts/export_scene.py -- --out DIR [--frames 1-24]
    .venv/bin/python scripts/export_scene.py FILE.blend --out DIR [--frames 1-24]

Every result the file's scene draws goes into one SVG per frame seen by the scene camera
(``operators.export.scene_svg_for``: a ``<g id="<result>">`` per result with its strokes and
its contour layer, far results first, each hidden where other objects cover it, strokes
following their deformed guidance). ``--frames``: one frame ``7`` or a range ``1-24``
(default: the current frame). Files: ``DIR/<scene>.svg`` for one frame, ``DIR/<scene>_0001.svg``
... for a range. Exit 2 with a message on
bad input (no file, no camera, no result, a bad range).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402

from dev.extension_dev import DevExtension  # noqa: E402


def _frames(text: str | None, scene) -> range:
    if text is None:
        return range(scene.frame_current, scene.frame_current + 1)
    try:
        start, _, end = text.partition("-")
        first, last = int(start), int(end or start)
    except ValueError:
        raise ValueError(f"--frames must be N or A-B, got {text!r}") from None
    if last < first:
        raise ValueError(f"--frames {text!r} is empty")
    return range(first, last + 1)


def _arguments(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("blend", nargs="?", help="the .blend file (with the bpy module; inside "
                        "Blender the file it opened)")
    parser.add_argument("--out", required=True, help="folder for the SVGs")
    parser.add_argument("--frames", help="N or A-B (default: the current frame)")
    return parser.parse_args(argv)


def main(argv: list[str]) -> int:
    args = _arguments(argv)
    blend = getattr(args, "blend", None)
    if blend:
        if not os.path.isfile(blend):
            print(f"export_scene: {blend!r} is not a file", file=sys.stderr)
            return 2
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(blend))
    extension = DevExtension()
    module = extension.enable()
    try:
        export = sys.modules[f"{module.__name__}.operators.export"]
        scene = bpy.context.scene
        if scene.camera is None:
            print(f"export_scene: scene {scene.name!r} has no camera", file=sys.stderr)
            return 2
        if not export.drawn_results(scene):
            print(f"export_scene: scene {scene.name!r} draws no Dream3DVG result", file=sys.stderr)
            return 2
        frames = _frames(args.frames, scene)
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            print(f"export_scene: --out {str(out)!r} is a file, not a folder", file=sys.stderr)
            return 2
        written = export.export_svg(bpy.context, None, str(out / f"{scene.name}.svg"), frames.start,
                                    frames.stop - 1)
        print(f"export_scene: wrote {len(written)} SVG file(s) to {out}")
        return 0
    except (ValueError, OSError) as exc:
        print(f"export_scene: {exc}", file=sys.stderr)
        return 2
    finally:
        extension.close()


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    sys.exit(main(argv))
