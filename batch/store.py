"""The batch's folder: ``results.jsonl`` (one line per finished item, appended) and one folder
per item, installed whole. Only the driver writes here, one item at a time.

A line that is no record (cut short by a crash, edited by hand) is moved, byte for byte, to
``results.damaged.jsonl`` when the folder is opened, and reported: ``results.jsonl`` keeps
valid lines only, each ending in a newline, so the next line is never appended onto a
partial one."""
from __future__ import annotations

import json
import os
import shutil
import sys
import uuid
from contextlib import suppress
from pathlib import Path

import jsonschema

RESULTS = "results.jsonl"
DAMAGED = "results.damaged.jsonl"
PARTIAL = ".partial"  # items being written; whatever is left here at start-up is dropped
GALLERY = "index.html"
# An item's folder.
ARTIFACT, BLEND, METRICS, CONTACT_SHEET, VIEWS = "artifact.npz", "result.blend", "metrics.json", "contact_sheet.png", "views"
# What the driver writes and the resume and the gallery read. A slug is a folder name here.
RECORD_SCHEMA = {
    "type": "object", "required": ["item", "slug", "status"],
    "properties": {"item": {"type": "string"}, "slug": {"type": "string", "pattern": r"^[a-z0-9-]+$"},
                   "status": {"enum": ["done", "failed"]}, "error": {"type": "string"},
                   "seconds": {"type": "number"}, "metrics": {"type": "object"}},
    "if": {"properties": {"status": {"const": "done"}}}, "then": {"required": ["metrics"]},
}
_VALIDATOR = jsonschema.Draft202012Validator(RECORD_SCHEMA)


def record_of_line(line: bytes) -> dict | None:
    """The record of one line of results.jsonl, or None when it is none."""
    try:
        record = json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    return record if _VALIDATOR.is_valid(record) else None


class Store:
    def __init__(self, out):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.out / PARTIAL, ignore_errors=True)
        self.damaged = self._set_aside_damage()

    def _set_aside_damage(self) -> list[int]:
        """Move the lines of results.jsonl that are no record into results.damaged.jsonl
        (appended, so nothing is lost), rewrite it whole through a rename, and report them;
        returns their line numbers."""
        path = self.out / RESULTS
        if not path.is_file():
            return []
        data = path.read_bytes()
        lines = [(number, line) for number, line in enumerate(data.split(b"\n"), 1) if line.strip()]
        bad = [(number, line) for number, line in lines if record_of_line(line) is None]
        if not bad and (not data or data.endswith(b"\n")):
            return []
        if bad:
            with open(self.out / DAMAGED, "ab") as f:
                f.write(b"".join(line + b"\n" for _, line in bad))
                f.flush()
                os.fsync(f.fileno())
            numbers = ", ".join(str(number) for number, _ in bad[:10]) + (" ..." if len(bad) > 10 else "")
            print(f"{path}: {len(bad)} damaged line(s) ({numbers}) moved to {self.out / DAMAGED}; "
                  "their items are run again", file=sys.stderr)
        kept = {number for number, _ in bad}
        partial = path.with_name(RESULTS + ".partial")
        partial.write_bytes(b"".join(line + b"\n" for number, line in lines if number not in kept))
        partial.replace(path)
        return [number for number, _ in bad]

    def latest(self) -> dict[str, dict]:
        """The last line of each item (by slug): a rerun's line supersedes the earlier ones."""
        path = self.out / RESULTS
        if not path.is_file():
            return {}
        records = (record_of_line(line) for line in path.read_bytes().split(b"\n") if line.strip())
        return {record["slug"]: record for record in records if record is not None}

    def done(self) -> set[str]:
        """The slugs whose last line is done and whose folder is there (a folder deleted by
        hand is made again)."""
        return {slug for slug, record in self.latest().items()
                if record["status"] == "done" and (self.out / slug).is_dir()}

    def install(self, slug: str, files: dict[str, bytes]) -> Path:
        """Write ``files`` into a fresh folder beside the result, then rename it into place: an
        item's folder is either absent or complete, never half written."""
        partial = self.out / PARTIAL / f"{slug}-{uuid.uuid4().hex[:8]}"
        for name, data in files.items():
            (partial / name).parent.mkdir(parents=True, exist_ok=True)
            (partial / name).write_bytes(data)
        final = self.out / slug
        if final.exists():  # an earlier run's copy (its line was lost): swap, then drop it
            old = partial.with_name(partial.name + "-old")
            final.rename(old)
            partial.rename(final)
            shutil.rmtree(old)
        else:
            partial.rename(final)
        with suppress(OSError):  # empty once nothing else is being written
            partial.parent.rmdir()
        return final

    def append(self, record: dict) -> None:
        with open(self.out / RESULTS, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
