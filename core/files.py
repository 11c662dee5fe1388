"""Checks on the files a run will write, made before the work that fills them."""
from __future__ import annotations

from pathlib import Path

__all__ = ["check_writable"]


def check_writable(path, what: str = "file") -> Path:
    """``path`` as a Path; ValueError naming it when no file can be written there. Checked by
    writing and removing a probe beside it, so permissions, read-only or virtual file
    systems (/proc) and missing drives all count, as they would for the real file."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"the {what} path {path} is a folder, not a file")
    probe = path.with_name(path.name + ".probe")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"cannot write the {what} {path}: {exc.strerror or exc}") from None
    return path
