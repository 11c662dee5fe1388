"""Property-based tests of what scripts/batch.py reads before Ray starts (issue 22 items 5, 8,
12): ``.jsonl`` item lists and a ``results.jsonl`` damaged by crashes or hand edits. No Ray:
the readers alone, derandomised, so every run tries the same cases."""
from __future__ import annotations

import json
from dataclasses import asdict

import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.training.config import MAX_PATHS, MAX_RESOLUTION, MAX_SEED
from batch.items import MAX_STEPS, ItemError, Settings, parse_items
from batch.store import DAMAGED, RESULTS, Store
from tests.core.test_fuzz import LOADED, TRIED, damage, loads_or_refuses

PROPERTY = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
# The settings' documented ranges (README, batch.py --help): the oracle the reader must agree with.
RANGES = {"paths": (1, MAX_PATHS), "steps": (1, MAX_STEPS), "resolution": (16, MAX_RESOLUTION), "seed": (0, MAX_SEED)}
CHOICES = {"style": ("sketch", "icon"), "up": ("Z", "Y")}


@pytest.fixture(scope="module", autouse=True)
def report_counts():
    yield
    print("\nproperty cases (tried, read):",
          json.dumps({k: (v, LOADED[k]) for k, v in TRIED.items() if k.startswith("batch")}))


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("items")
    trimesh.creation.box().export(folder / "box.obj")
    return folder


def acceptable(entry) -> bool:
    """Whether a line is valid, decided from the documented rules alone."""
    if not isinstance(entry, dict) or not isinstance(entry.get("item"), str) or set(entry) - {"item", *asdict(Settings())}:
        return False
    for key, value in entry.items():
        if key in RANGES and not (type(value) is int and RANGES[key][0] <= value <= RANGES[key][1]):
            return False
        if key in CHOICES and not (isinstance(value, str) and value in CHOICES[key]):
            return False
        if key == "blend" and type(value) is not bool:
            return False
    item = entry["item"]
    return item == "box.obj" or (item.startswith("text:") and bool(item[5:].strip()))


json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.integers(-2 ** 40, 2 ** 40),
                      st.sampled_from([0, 1, 16, 224, 1024, 1025, 4096, 4097, MAX_STEPS, MAX_STEPS + 1, MAX_SEED]),
                      st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=6),
                      st.sampled_from(["sketch", "icon", "Z", "Y", "no", "ten", "box.obj", "text:a cat", "text:"]))
json_value = st.one_of(json_leaf, st.lists(json_leaf, max_size=2), st.dictionaries(st.text(max_size=3), json_leaf, max_size=2))
keys = st.sampled_from(["item", "style", "paths", "steps", "resolution", "seed", "up", "blend", "stpes", ""])
# Values at and just past each bound, and the type slips a hand-written list makes.
near_valid = {"style": st.sampled_from(["sketch", "icon", "Sketch"]), "paths": st.one_of(st.integers(0, 4097), st.booleans()),
              "steps": st.sampled_from([0, 1, 600, MAX_STEPS, MAX_STEPS + 1, 3.0]), "resolution": st.integers(15, 1025),
              "seed": st.sampled_from([-1, 0, 7, MAX_SEED, MAX_SEED + 1]), "up": st.sampled_from(["Z", "Y", "X", "z"]),
              "blend": st.one_of(st.booleans(), st.sampled_from(["no", 0, 1]))}
lines = st.one_of(st.dictionaries(keys, json_value, max_size=5),
                  st.fixed_dictionaries({"item": st.sampled_from(["box.obj", "text:a cat"])}, optional=near_valid),
                  st.fixed_dictionaries({"item": st.sampled_from(["box.obj", "text:a cat", "missing.obj", "."])},
                                        optional={k: json_value for k in ("style", "paths", "steps", "up", "blend")}),
                  json_value)


@PROPERTY
@given(lines)
def test_a_list_line_is_taken_exactly_as_written_or_refused_naming_its_line(folder, entry):
    listing = folder / "list.jsonl"
    listing.write_text(json.dumps(entry) + "\n", encoding="utf-8")
    items = loads_or_refuses("batch .jsonl line", ItemError, lambda: parse_items([str(listing)], Settings()),
                             names=[f"{listing}:1"])
    assert (items is not None) == acceptable(entry), entry
    if items is not None:  # nothing coerced: every value the line gives is the one used
        used = asdict(items[0].settings)
        assert all(used[k] == v and type(used[k]) is type(v) for k, v in entry.items() if k != "item")


@PROPERTY
@given(st.data())
def test_a_list_file_of_any_bytes_is_read_or_refused_by_name(folder, data):
    good = '\ufeff{"item": "box.obj", "steps": 3}\n{"item": "text:a cat"}\n'.encode("utf-8")  # with a BOM
    listing = folder / "bytes.jsonl"
    listing.write_bytes(damage(data, good))
    loads_or_refuses("batch .jsonl bytes", ItemError, lambda: parse_items([str(listing)], Settings()),
                     names=[str(listing)])


def test_a_byte_order_mark_is_read_and_a_non_utf8_byte_names_its_line(folder):
    listing = folder / "bom.jsonl"
    listing.write_bytes('\ufeff{"item": "box.obj", "steps": 3}\n'.encode("utf-8"))
    [item] = parse_items([str(listing)], Settings())
    assert item.settings.steps == 3 and item.item == str(folder / "box.obj")
    listing.write_bytes(b'{"item": "box.obj"}\n{"item": "b\xe9.obj"}\n')
    with pytest.raises(ItemError, match=rf"{listing}:2: not UTF-8 text \(byte 0xe9\)"):
        parse_items([str(listing)], Settings())


def test_a_mesh_edited_in_place_is_a_new_item(folder):
    mesh = folder / "edited.obj"
    trimesh.creation.box().export(mesh)
    [before] = parse_items([str(mesh)], Settings())
    trimesh.creation.icosphere().export(mesh)
    [after] = parse_items([str(mesh)], Settings())
    assert before.item == after.item and before.slug != after.slug
    assert parse_items([str(mesh)], Settings())[0].slug == after.slug  # the same bytes: the same item


def is_record(line: bytes) -> bool:
    """What the driver writes, checked by hand: the oracle of the store's schema."""
    try:
        r = json.loads(line)
    except ValueError:  # UnicodeDecodeError included
        return False
    return (isinstance(r, dict) and isinstance(r.get("item"), str) and isinstance(r.get("slug"), str)
            and r["slug"] != "" and set(r["slug"]) <= set("abcdefghijklmnopqrstuvwxyz0123456789-")
            and r.get("status") in ("done", "failed") and isinstance(r.get("error", ""), str)
            and type(r.get("seconds", 0)) in (int, float) and isinstance(r.get("metrics", {}), dict)
            and (r["status"] == "failed" or "metrics" in r))


def record(i: int) -> dict:
    return {"item": f"/m/{i}.obj", "slug": f"m{i}-0000000{i % 10}", "status": "done" if i % 3 else "failed",
            "seconds": 1.5 * i, **({"metrics": {"kind": "mesh"}} if i % 3 else {"error": "MeshFileError: x"})}


@PROPERTY
@given(st.integers(0, 6), st.lists(st.sampled_from([b"[]", b'{"slug": "x"}', b"{", b"\xff\xfe", b'"done"',
                                                      b'{"item": "a", "slug": "../up", "status": "done", "metrics": {}}',
                                                      b'{"item": "a", "slug": "a", "status": "done"}']), max_size=3),
       st.data())
def test_a_damaged_results_file_keeps_every_line_and_resumes(tmp_path_factory, n, junk, data):
    """Records, junk lines, then a last line cut short (a crash) and byte damage: opening the
    folder never raises, moves exactly the lines that are no record aside byte for byte, and
    an appended record is read back whole."""
    out = tmp_path_factory.mktemp("store")
    blob = b"".join(json.dumps(record(i)).encode() + b"\n" for i in range(n))
    blob += b"".join(line + b"\n" for line in junk)
    blob = damage(data, blob) if blob else blob
    (out / RESULTS).write_bytes(blob)
    written = [line for line in blob.split(b"\n") if line.strip()]
    TRIED["batch results.jsonl damage"] += 1
    store = Store(out)
    LOADED["batch results.jsonl damage"] += not store.damaged  # read as it was: no line set aside
    kept = [line for line in (out / RESULTS).read_bytes().split(b"\n") if line.strip()]
    aside = [line for line in (out / DAMAGED).read_bytes().split(b"\n") if line.strip()] if (out / DAMAGED).exists() else []
    assert sorted(kept + aside) == sorted(written)  # nothing lost, nothing made up
    assert kept == [line for line in written if is_record(line)]  # every record stays, in order; all else goes
    assert (out / RESULTS).read_bytes().endswith(b"\n") or not kept
    store.append(record(7))
    assert store.latest()[record(7)["slug"]] == record(7)
