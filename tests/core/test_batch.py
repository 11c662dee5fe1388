"""scripts/batch.py (issue 13) on one local Ray of 2 workers shared by the module: good and
bad items, resume, a worker killed mid-item, .jsonl overrides, and the gallery in a real
headless browser. Items are tiny (4 steps, 64 px, small meshes)."""
import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import trimesh

ray = pytest.importorskip("ray")
from scripts import batch  # noqa: E402
from scripts.batch_store import RESULTS  # noqa: E402

TINY = ["--steps", "4", "--paths", "4", "--resolution", "64", "--no-blend"]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module", autouse=True)
def cluster():
    batch.start_ray(None, workers=2)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("items")
    trimesh.creation.icosphere(subdivisions=1).export(folder / "ball.obj")
    trimesh.creation.box().export(folder / "box.stl")
    trimesh.creation.cylinder(radius=0.5, height=1.0, sections=12).export(folder / "can.ply")  # a mesh .ply
    (folder / "bad.obj").write_text("this is no mesh\n")
    return folder


def lines(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / RESULTS).read_text().splitlines()]


def complete(folder: Path) -> bool:
    return (all((folder / name).is_file() for name in ("artifact.npz", "contact_sheet.png", "metrics.json"))
            and len(list((folder / "views").glob("view_*.svg"))) == 16)


@pytest.fixture(scope="module")
def first_run(meshes, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch")
    items = [str(meshes / name) for name in ("ball.obj", "box.stl", "can.ply", "bad.obj")]
    return out, items, batch.main([*items, "--out", str(out), *TINY])


def test_good_items_are_done_and_a_bad_file_fails_with_its_message(first_run):
    out, items, code = first_run
    assert code == 1
    by_item = {r["item"]: r for r in lines(out)}
    assert sorted(by_item) == sorted(items)
    failed = by_item[items[3]]
    assert failed["status"] == "failed" and "MeshFileError" in failed["error"] and "bad.obj" in failed["error"]
    for item in items[:3]:
        record = by_item[item]
        assert record["status"] == "done" and complete(Path(record["artifact"]).parent)
        assert record["metrics"]["kind"] == "mesh" and record["seconds"] > 0
    page = (out / "index.html").read_text()
    assert all(Path(item).name in page for item in items) and "holds no triangle mesh" in page
    assert not (out / ".partial").exists()


def test_a_rerun_skips_the_done_items_and_retries_the_failed_one(first_run, capsys):
    out, items, _ = first_run
    stamps = {r["slug"]: (out / r["slug"] / "artifact.npz").stat().st_mtime_ns for r in lines(out) if r["status"] == "done"}
    before = len(lines(out))
    capsys.readouterr()
    assert batch.main([*items, "--out", str(out), *TINY]) == 1
    printed = capsys.readouterr().out
    assert "3 of 4 items already done, skipped" in printed and "0 done, 1 failed, 3 skipped" in printed
    new = lines(out)[before:]
    assert [(r["item"], r["status"]) for r in new] == [(items[3], "failed")]  # no work for the done ones
    assert {slug: (out / slug / "artifact.npz").stat().st_mtime_ns for slug in stamps} == stamps


def _workers_running_an_item() -> list[int]:
    """Pids of this test's Ray workers (descendants of this process) inside ``generate_item``."""
    def ancestors(pid):
        while pid > 1:
            with open(f"/proc/{pid}/stat") as f:
                pid = int(f.read().rsplit(")", 1)[1].split()[1])
            yield pid
    found = []
    for entry in os.listdir("/proc"):
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                title = f.read()
            if title.startswith(b"ray::generate_item") and os.getpid() in ancestors(int(entry)):
                found.append(int(entry))
        except (OSError, ValueError):  # gone meanwhile, or not a process
            continue
    return found


def test_an_item_whose_worker_is_killed_is_retried_and_done_once(meshes, tmp_path):
    out = tmp_path / "batch"
    result = {}
    run = threading.Thread(target=lambda: result.setdefault("code", batch.main(
        [str(meshes / "ball.obj"), "--out", str(out), *TINY])))
    run.start()
    deadline, killed = time.monotonic() + 60, None
    while killed is None and time.monotonic() < deadline and run.is_alive():
        pids = _workers_running_an_item()
        if pids:
            killed = pids[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    run.join(120)
    assert killed is not None, "no worker was seen holding the item"
    assert result["code"] == 0
    [record] = lines(out)
    assert record["status"] == "done" and complete(out / record["slug"])
    assert sorted(p.name for p in out.iterdir()) == sorted([record["slug"], RESULTS, "index.html"])


def test_a_jsonl_list_with_per_item_overrides_is_honoured(meshes, tmp_path):
    listing = meshes / "list.jsonl"
    listing.write_text("\n".join(json.dumps(entry) for entry in [
        {"item": "ball.obj", "style": "icon", "steps": 3},
        {"item": "box.stl", "paths": 5, "seed": 2},
        {"item": "text:a corgi", "steps": 2}]) + "\n")
    out = tmp_path / "batch"
    assert batch.main([str(listing), "--out", str(out), *TINY]) == 1
    by_item = {r["item"]: r for r in lines(out)}
    icon, box = by_item[str(meshes / "ball.obj")], by_item[str(meshes / "box.stl")]
    assert (icon["status"], icon["metrics"]["style"], icon["metrics"]["steps"]) == ("done", "icon", 3)
    config = json.loads((out / box["slug"] / "metrics.json").read_text())["config"]
    assert (config["n_paths"], config["seed"], config["steps"], config["resolution"]) == (5, 2, 4, 64)
    text = by_item["text:a corgi"]  # no Stable Diffusion weights here: a clean failure naming them
    assert text["status"] == "failed" and text["error"].startswith("WeightsMissing") and "hf download" in text["error"]


def test_a_bad_list_line_stops_before_any_work_with_exit_2(tmp_path):
    listing = tmp_path / "list.jsonl"
    listing.write_text('{"item": "a.obj", "stpes": 3}\n')
    with pytest.raises(SystemExit) as stop:
        batch.main([str(listing), "--out", str(tmp_path / "out")])
    assert stop.value.code == 2


PROBE = """<script>window.addEventListener("load", () => {
  const images = [...document.images], order = () => [...document.querySelectorAll("#results tbody tr")]
    .map(r => r.cells[3].textContent.trim()).join(",");
  const th = [...document.querySelectorAll("#results th")].find(h => h.textContent === "seconds");
  th.click(); const up = order(); th.click(); const down = order();
  document.body.insertAdjacentHTML("beforeend", `<pre id="probe">${JSON.stringify({
    images: images.length, loaded: images.filter(i => i.complete && i.naturalWidth > 0).length, up, down})}</pre>`);
});</script>"""


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (apt-get install chromium) for the browser test")
def test_the_gallery_loads_its_images_and_sorts_in_headless_chromium(first_run):
    out, items, _ = first_run
    probe = out / "probe.html"  # beside index.html, so its relative links resolve the same
    probe.write_text((out / "index.html").read_text().replace("</body>", PROBE + "</body>"))
    browser = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--window-size=1400,1100"]
    dom = subprocess.run([*browser, "--virtual-time-budget=5000", "--dump-dom", probe.as_uri()],
                         capture_output=True, text=True, timeout=60).stdout
    found = json.loads(dom.rsplit('<pre id="probe">', 1)[1].split("</pre>")[0])  # the last: not the script's own text
    assert found["images"] == 6 and found["loaded"] == 6  # a thumbnail and a sheet per done item
    up, down = ([float(s) for s in found[key].split(",")] for key in ("up", "down"))
    assert up == sorted(up) and down == sorted(up, reverse=True) and len(up) == 4
    shot = out / "gallery.png"
    subprocess.run([*browser, f"--screenshot={shot}", (out / "index.html").as_uri()], capture_output=True, timeout=60)
    assert shot.stat().st_size > 20_000


def test_core_never_imports_ray():
    core = Path(batch.ROOT) / "core"
    assert not [p.name for p in core.rglob("*.py") if "import ray" in p.read_text() or "from ray" in p.read_text()]
