"""The batch's folder: ``results.jsonl`` (one line per finished item, appended) and one folder
per item, installed whole. Only the driver writes here, one item at a time."""
from __future__ import annotations

import json
import shutil
import uuid
from contextlib import suppress
from pathlib import Path

RESULTS = "results.jsonl"
PARTIAL = ".partial"  # items being written; whatever is left here at start-up is dropped
GALLERY = "index.html"
# An item's folder.
ARTIFACT, BLEND, METRICS, CONTACT_SHEET, VIEWS = "artifact.npz", "result.blend", "metrics.json", "contact_sheet.png", "views"


class Store:
    def __init__(self, out):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.out / PARTIAL, ignore_errors=True)

    def latest(self) -> dict[str, dict]:
        """The last line of each item (by slug): a rerun's line supersedes the earlier ones."""
        path = self.out / RESULTS
        if not path.is_file():
            return {}
        records = {}
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a crash: that item is redone
                continue
            records[record["slug"]] = record
        return records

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
