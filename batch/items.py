"""The items of a batch: what ``scripts/batch.py ITEM...`` and its ``.jsonl`` lists name.

An item is a mesh file, a 3DGS ``.ply`` splat or ``text:PROMPT``, with the command's settings
and, from a ``.jsonl`` line, its own overrides. Every setting is checked here, before Ray
starts, with the product's own rules (``GenerateConfig``). Its ``slug`` (its folder under
``--out``) carries a hash of the item, of the file's bytes and of every setting, so a rerun
of the same command finds its finished items, and a changed setting or a file edited in
place makes new ones.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import jsonschema

from core.gaussians.capture import crop_box
from core.guidance.detail import DETAIL
from core.guidance.splat import GROUNDS
from core.meshfile import UP_AXES
from core.training.config import GenerateConfig

TEXT_PREFIX = "text:"
LIST_SUFFIX = ".jsonl"
STYLES = ("sketch", "icon")
# A step takes a third of a second on two CPU cores: more than this is days per item, a typo.
MAX_STEPS = 100_000
# The GenerateConfig setting each item setting is checked as.
CONFIG_NAMES = {"paths": "n_paths", "steps": "steps", "resolution": "resolution", "seed": "seed", "detail": "detail"}
# One line of a .jsonl list: the JSON types; the ranges are GenerateConfig's (``_checked``).
LINE_SCHEMA = {
    "type": "object", "required": ["item"], "additionalProperties": False,
    "properties": {"item": {"type": "string", "minLength": 1}, "style": {"enum": list(STYLES)},
                   "paths": {"type": "integer"}, "steps": {"type": "integer"}, "resolution": {"type": "integer"},
                   "seed": {"type": "integer"}, "up": {"enum": list(UP_AXES)}, "blend": {"type": "boolean"},
                   "detail": {"type": "number"}, "ground": {"enum": list(GROUNDS)},
                   "crop": {"type": "array", "items": {"type": "number"}, "minItems": 6, "maxItems": 6}},
}


class ItemError(ValueError):
    """An item or setting that cannot be run (the message names the file and line, or the flag)."""


@dataclass(frozen=True)
class Settings:
    style: str = "sketch"
    paths: int | None = None  # None: the style's default in dev/cases.py
    steps: int | None = None
    resolution: int = 224
    seed: int = 0
    up: str = "Z"
    blend: bool = True
    detail: float = DETAIL
    crop: tuple | None = None  # splats: the box (x0, y0, z0, x1, y1, z1) in the file's frame
    ground: str = "drop"


SETTINGS = tuple(f.name for f in fields(Settings))


def flags_of(settings: Settings) -> list[str]:
    """The ``scripts/batch.py`` flags that give an item exactly ``settings`` (so its slug)."""
    flags = ["--style", settings.style]
    for name in ("paths", "steps", "resolution", "seed", "up", "detail", "ground"):
        value = getattr(settings, name)
        if value is not None:  # None: the style's default, which no flag is
            flags += [f"--{name}", str(value)]
    if settings.crop is not None:
        flags += ["--crop", *map(str, settings.crop)]
    return flags + ([] if settings.blend else ["--no-blend"])


@dataclass(frozen=True)
class Item:
    item: str  # as results.jsonl names it: an absolute file path or text:PROMPT
    settings: Settings
    digest: str | None = None  # sha1 of the file's bytes; None: text, or a file only the cluster reads

    @property
    def prompt(self) -> str | None:
        return self.item[len(TEXT_PREFIX):] if self.item.startswith(TEXT_PREFIX) else None

    @property
    def slug(self) -> str:
        name = self.prompt if self.prompt is not None else Path(self.item).stem
        words = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")[:40] or "item"
        key = json.dumps([self.item, self.digest, asdict(self.settings)], sort_keys=True)
        return f"{'text-' if self.prompt is not None else ''}{words}-{hashlib.sha1(key.encode()).hexdigest()[:8]}"


def check_settings(settings: Settings, name_of) -> Settings:
    """``settings`` if GenerateConfig takes each of them; else ItemError with ``name_of(setting)``
    (a flag, or a list's line and key) and GenerateConfig's reason."""
    for name, config_name in CONFIG_NAMES.items():
        value = getattr(settings, name)
        if value is None:
            continue
        try:
            GenerateConfig.from_dict({"style": settings.style, config_name: value})
        except ValueError as exc:
            raise ItemError(f"{name_of(name)}: {exc}") from None
    if settings.steps is not None and settings.steps > MAX_STEPS:
        raise ItemError(f"{name_of('steps')}: steps must be at most {MAX_STEPS}, got {settings.steps}")
    if settings.crop is not None:
        try:
            crop_box(settings.crop[:3], settings.crop[3:])
        except ValueError as exc:
            raise ItemError(f"{name_of('crop')}: {exc}") from None
        settings = replace(settings, crop=tuple(float(v) for v in settings.crop))  # a list's array: hashable
    return settings


def _item(item: str, settings: Settings, base: Path, where: str, local: bool) -> Item:
    """The item with its file's digest; ItemError for an empty prompt, a folder, a list inside
    a list, or (``local``: this machine runs it) a file that is not there."""
    if item.startswith(TEXT_PREFIX):
        if not item[len(TEXT_PREFIX):].strip():
            raise ItemError(f"{where}: {item!r} has no prompt after {TEXT_PREFIX!r}")
        return Item(item, settings)
    path = (base / item).resolve()
    if path.is_dir():
        raise ItemError(f"{where}: {path} is a folder, not a mesh or splat file")
    if path.suffix == LIST_SUFFIX:
        raise ItemError(f"{where}: {path} is an item list; a list names mesh, splat or text items only")
    if not path.is_file():
        if local:
            raise ItemError(f"{where}: {path} does not exist")
        return Item(str(path), settings)  # on the cluster's disks: its nodes read it
    try:
        with open(path, "rb") as f:
            digest = hashlib.file_digest(f, "sha1").hexdigest()
    except OSError as exc:
        raise ItemError(f"{where}: cannot read {path}: {exc.strerror or exc}") from None
    return Item(str(path), settings, digest)


def _lines(path: Path) -> list[str]:
    """The list's lines (UTF-8, a byte order mark allowed); ItemError naming a bad byte's line."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ItemError(f"item list {path}: cannot read it: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8-sig").splitlines()
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise ItemError(f"{path}:{line}: not UTF-8 text (byte {data[exc.start]:#04x}); save the list as UTF-8") \
            from None


def _jsonl_items(path: Path, defaults: Settings, local: bool) -> list[Item]:
    items = []
    validator = jsonschema.Draft202012Validator(LINE_SCHEMA)
    for number, line in enumerate(_lines(path), 1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ItemError(f"{where}: not JSON ({exc})") from None
        error = jsonschema.exceptions.best_match(validator.iter_errors(entry))
        if error is not None:
            key = "".join(f"[{p!r}]" for p in error.absolute_path)
            raise ItemError(f"{where}: {'line' if not key else 'value' + key}: {error.message} "
                            f"(a line is {{\"item\": ..., and any of {', '.join(SETTINGS)}}})")
        settings = check_settings(replace(defaults, **{k: v for k, v in entry.items() if k != "item"}),
                                  lambda name: f"{where}: {name!r}")
        # Relative paths in a list are relative to the list, so it can travel with its meshes.
        items.append(_item(entry["item"], settings, path.parent, where, local))
    return items


def parse_items(args: list[str], defaults: Settings, local: bool = True) -> list[Item]:
    """The items of the command line in order, ``.jsonl`` lists expanded, repeats dropped.
    ``defaults`` are the command's flags, already checked (``check_settings``); ``local``:
    the items run on this machine, so their files must be here."""
    items = []
    for arg in args:
        if arg.endswith(LIST_SUFFIX) and not arg.startswith(TEXT_PREFIX):
            path = Path(arg)
            if not path.is_file():
                raise ItemError(f"item list {arg} does not exist")
            items += _jsonl_items(path, defaults, local)
        else:
            items.append(_item(arg, defaults, Path.cwd(), arg, local))
    return list(dict.fromkeys(items))
