"""The items of a batch: what ``scripts/batch.py ITEM...`` and its ``.jsonl`` lists name.

An item is a mesh file, a 3DGS ``.ply`` splat or ``text:PROMPT``, with the command's settings
and, from a ``.jsonl`` line, its own overrides. Its ``slug`` (its folder under ``--out``)
carries a hash of the item and every setting, so a rerun of the same command finds its
finished items and a changed setting makes new ones.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, replace
from pathlib import Path

TEXT_PREFIX = "text:"
# What a .jsonl line may override (the command's flags of the same names).
SETTINGS = ("style", "paths", "steps", "resolution", "seed", "up", "blend")
STYLES = ("sketch", "icon")


class ItemError(ValueError):
    """An item list that cannot be read (the message names the file and line)."""


@dataclass(frozen=True)
class Settings:
    style: str = "sketch"
    paths: int | None = None  # None: the style's default in scripts/demo.py
    steps: int | None = None
    resolution: int = 224
    seed: int = 0
    up: str = "Z"
    blend: bool = True


@dataclass(frozen=True)
class Item:
    item: str  # as results.jsonl names it: an absolute file path or text:PROMPT
    settings: Settings

    @property
    def prompt(self) -> str | None:
        return self.item[len(TEXT_PREFIX):] if self.item.startswith(TEXT_PREFIX) else None

    @property
    def slug(self) -> str:
        name = self.prompt if self.prompt is not None else Path(self.item).stem
        words = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")[:40] or "item"
        key = json.dumps([self.item, asdict(self.settings)], sort_keys=True)
        return f"{'text-' if self.prompt is not None else ''}{words}-{hashlib.sha1(key.encode()).hexdigest()[:8]}"


def _named(item: str, base: Path) -> str:
    return item if item.startswith(TEXT_PREFIX) else str((base / item).resolve())


def _checked(settings: Settings, where: str) -> Settings:
    if settings.style not in STYLES:
        raise ItemError(f"{where}: style must be one of {list(STYLES)}, got {settings.style!r}")
    return settings


def _jsonl_items(path: Path, defaults: Settings) -> list[Item]:
    items = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ItemError(f"{where}: not JSON ({exc})") from None
        if not isinstance(entry, dict) or not isinstance(entry.get("item"), str):
            raise ItemError(f'{where}: each line is an object with an "item" string')
        unknown = sorted(set(entry) - {"item", *SETTINGS})
        if unknown:
            raise ItemError(f"{where}: unknown key {unknown[0]!r} (known: item, {', '.join(SETTINGS)})")
        overrides = {k: v for k, v in entry.items() if k != "item"}
        # Relative paths in a list are relative to the list, so it can travel with its meshes.
        items.append(Item(_named(entry["item"], path.parent), _checked(replace(defaults, **overrides), where)))
    return items


def parse_items(args: list[str], defaults: Settings) -> list[Item]:
    """The items of the command line in order, ``.jsonl`` lists expanded, repeats dropped."""
    items = []
    for arg in args:
        if arg.endswith(".jsonl") and not arg.startswith(TEXT_PREFIX):
            path = Path(arg)
            if not path.is_file():
                raise ItemError(f"item list {arg} does not exist")
            items += _jsonl_items(path, defaults)
        else:
            items.append(Item(_named(arg, Path.cwd()), _checked(defaults, arg)))
    return list(dict.fromkeys(items))
