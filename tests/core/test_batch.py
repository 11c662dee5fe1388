"""scripts/batch.py (issue 13) on one local Ray of 2 workers shared by the module: good and
bad items, resume, a worker killed mid-item, .jsonl overrides, and the gallery in a real
headless browser. Items are tiny (4 steps, 64 px, small meshes)."""
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

ray = pytest.importorskip("ray")
from batch import cli  # noqa: E402
from batch.items import Item, Settings, parse_items  # noqa: E402
from batch.store import BLEND, DAMAGED, RESULTS  # noqa: E402
from batch.worker import run_item, spread_warning  # noqa: E402

TINY = ["--steps", "4", "--paths", "4", "--resolution", "64", "--no-blend"]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module", autouse=True)
def cluster():
    cli.start_ray(None, workers=2)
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
    return out, items, cli.main([*items, "--out", str(out), *TINY])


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
    assert cli.main([*items, "--out", str(out), *TINY]) == 1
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
    run = threading.Thread(target=lambda: result.setdefault("code", cli.main(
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
    assert cli.main([str(listing), "--out", str(out), *TINY]) == 1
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
        cli.main([str(listing), "--out", str(tmp_path / "out")])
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
    core = Path(cli.ROOT) / "core"
    assert not [p.name for p in core.rglob("*.py") if "import ray" in p.read_text() or "from ray" in p.read_text()]


# -- issue 22: bad input refused before Ray, every .blend written, damage survived, Ctrl-C --------

@pytest.fixture
def no_ray(monkeypatch):
    """A batch that must stop before Ray: starting it fails the test."""
    def started(*_args):
        raise AssertionError("Ray was started for a refused batch")
    monkeypatch.setattr(cli, "start_ray", started)


@pytest.mark.parametrize("args, message", [
    (["--steps", "0"], r"--steps: steps must be an integer >= 1, got 0"),
    (["--steps", "1000001"], r"--steps: steps must be at most 100000"),
    (["--resolution", "8"], r"--resolution: resolution must be an integer in \[16, 1024\], got 8"),
    (["--seed", "-7"], r"--seed: seed must be an integer in \[0, "),
    (["--item-cpus", "100"], r"--item-cpus 100 is more than the \d+ CPUs of the local Ray"),
    (["--item-cpus", "0"], r"--item-cpus must be a number > 0, got 0"),
    (["--item-cpus", "nan"], r"--item-cpus must be a number > 0, got nan"),
    (["--workers", "-1"], r"--workers must be at least 1, got -1"),
    (["--address", "127.0.0.1:1"], r"--address 127.0.0.1:1: no Ray cluster answers there .*refused"),
    (["--address", "nonsense"], r"--address 'nonsense' is none of auto"),
])
def test_bad_flags_stop_before_ray_with_exit_2(meshes, tmp_path, capsys, no_ray, args, message):
    with pytest.raises(SystemExit) as stop:
        cli.main([str(meshes / "ball.obj"), "--out", str(tmp_path / "out"), *args])
    assert stop.value.code == 2 and re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("line, message", [
    ('{"item": "ball.obj", "up": {}}', r":1: value\['up'\]: \{\} is not one of \['Z', 'Y'\]"),
    ('{"item": "ball.obj", "paths": [4]}', r":1: value\['paths'\]: \[4\] is not of type 'integer'"),
    ('{"item": "ball.obj", "blend": "no"}', r":1: value\['blend'\]: 'no' is not of type 'boolean'"),
    ('{"item": "ball.obj", "steps": "ten"}', r":1: value\['steps'\]: 'ten' is not of type 'integer'"),
    ('{"item": "ball.obj", "steps": 0}', r":1: 'steps': steps must be an integer >= 1, got 0"),
    ('{"item": "."}', r":1: .* is a folder, not a mesh or splat file"),
    ('{"item": "gone.obj"}', r":1: .*gone.obj does not exist"),
])
def test_bad_list_lines_stop_before_ray_naming_the_line(meshes, tmp_path, capsys, no_ray, line, message):
    listing = meshes / "bad.jsonl"
    listing.write_text(line + "\n")
    with pytest.raises(SystemExit) as stop:
        cli.main([str(listing), "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and re.search(re.escape(str(listing)) + message, capsys.readouterr().err)


def test_an_out_that_is_a_file_or_unwritable_stops_with_exit_2(meshes, tmp_path, capsys, no_ray):
    (tmp_path / "file").write_text("x")
    for out, message in ((tmp_path / "file", "is a file, not a folder"), ("/proc/batch", "cannot write")):
        with pytest.raises(SystemExit) as stop:
            cli.main([str(meshes / "ball.obj"), "--out", str(out)])
        assert stop.value.code == 2 and message in capsys.readouterr().err


def test_every_mesh_item_of_one_worker_gets_its_blend(meshes, tmp_path):
    """Two mesh items in one process (as a Ray worker runs them): each .blend is written and
    holds its own source mesh, read back by Blender."""
    bpy = pytest.importorskip("bpy")
    settings = Settings(steps=2, paths=4, resolution=64)
    for name in ("ball.obj", "box.stl"):
        files = run_item(Item(str(meshes / name), settings))["files"]
        (tmp_path / name).with_suffix(".blend").write_bytes(files[BLEND])
    for name in ("ball.obj", "box.stl"):
        bpy.ops.wm.open_mainfile(filepath=str((tmp_path / name).with_suffix(".blend")))
        source = bpy.data.objects["Dream3DVG demo source"].data
        assert len(source.vertices) == len(trimesh.load(meshes / name, process=True).vertices)
        assert len(bpy.data.objects["Dream3DVG demo"].data.splines) >= 1


def test_parts_far_apart_are_warned_of():
    far = trimesh.util.concatenate([trimesh.creation.box(), trimesh.creation.box().apply_translation([1000, 0, 0])])
    assert "2 parts lie far apart" in spread_warning(far)
    near = trimesh.util.concatenate([trimesh.creation.box(), trimesh.creation.box().apply_translation([3, 0, 0])])
    assert spread_warning(near) is None and spread_warning(trimesh.creation.box()) is None


def test_a_damaged_results_file_is_set_aside_and_the_cut_item_alone_is_redone(first_run, tmp_path, capsys):
    source, items, _ = first_run
    out = tmp_path / "copy"
    shutil.copytree(source, out)
    text = (out / RESULTS).read_text().splitlines()
    done = [json.loads(line) for line in text if json.loads(line)["status"] == "done"]
    cut = done[-1]
    lines = [line for line in text if json.loads(line)["slug"] != cut["slug"]]
    junk = ["[]", '{"slug": "x"}']
    # A crash mid-write: the cut item's line half written, then hand edits.
    (out / RESULTS).write_text("\n".join(lines + junk) + "\n" + json.dumps(cut)[:40])
    capsys.readouterr()
    assert cli.main([*items, "--out", str(out), *TINY]) == 1
    err = capsys.readouterr().err
    assert "3 damaged line(s)" in err and DAMAGED in err
    records = [json.loads(line) for line in (out / RESULTS).read_text().splitlines()]  # every line valid
    redone = records[len(lines):]
    assert sorted((r["item"], r["status"]) for r in redone) == sorted([(cut["item"], "done"), (items[3], "failed")])
    assert (out / DAMAGED).read_text().splitlines() == junk + [json.dumps(cut)[:40]]


def test_ctrl_c_ends_with_a_message_and_keeps_what_is_done(meshes, tmp_path):
    out = tmp_path / "batch"
    # Ctrl-C as in a terminal: a suite started in the background (``cmd &``) ignores SIGINT,
    # and its children would inherit that.
    proc = subprocess.Popen([sys.executable, str(Path(cli.ROOT) / "scripts" / "batch.py"), str(meshes / "ball.obj"),
                             "--out", str(out), "--workers", "1", "--steps", "5000", "--resolution", "32",
                             "--no-blend"], stderr=subprocess.PIPE, text=True, cwd=cli.ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not _workers_running_an_item() and time.monotonic() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130 and "Traceback" not in err and "interrupted" in err, err
    assert not (out / ".partial").exists()


# -- issue 23 items 4-5: the cores of a small batch, per-item progress, the gallery's rerun -------

@pytest.mark.parametrize("items, free, largest, shares", [
    (1, 2, 2, [2]), (2, 2, 2, [1, 1]), (5, 2, 2, [1] * 5), (3, 8, 8, [3, 3, 2]),
    (1, 32, 8, [8]), (2, 3.5, 4, [2, 1]), (1, 0, 2, [1]), (0, 4, 4, []),
])
def test_fewer_items_than_free_cpus_share_them(items, free, largest, shares):
    assert cli.cpu_shares(items, free, largest) == shares


def test_a_lone_item_trains_on_every_cpu_and_shows_each_step(meshes, tmp_path, capsys):
    """On the 2-CPU cluster one item gets 2 torch threads (the worker's own count), and the
    command line names its phases in order and its steps, each with an ETA."""
    out, steps = tmp_path / "batch", 80  # training spans several of the command line's 1 s polls
    capsys.readouterr()
    assert cli.main([str(meshes / "ball.obj"), "--out", str(out), "--steps", str(steps), "--paths", "4",
                       "--resolution", "64", "--no-blend"]) == 0
    [record] = lines(out)
    assert record["metrics"]["threads"] == 2
    err = capsys.readouterr().err
    shown = [int(s) for s in re.findall(rf"ball\.obj: train (\d+)/{steps} ETA \d\d:\d\d", err)]
    assert shown and shown == sorted(shown) and shown[-1] <= steps
    phases = [m for m in re.findall(r"ball\.obj: (load|train|views|metrics)", err)]
    firsts = sorted(set(phases), key=phases.index)
    assert firsts == [p for p in ("load", "train", "views", "metrics") if p in firsts] and "train" in firsts


def test_items_as_many_as_cpus_get_one_thread_each(first_run):
    out, _, _ = first_run
    assert {r["metrics"]["threads"] for r in lines(out) if r["status"] == "done"} == {1}


FILTER_PROBE = """<script>window.addEventListener("load", () => {
  const rows = () => [...document.querySelectorAll("#results tbody tr")].filter(r => !r.hidden)
    .map(r => r.cells[1].textContent), figures = () => [...document.querySelectorAll("figure")].filter(f => !f.hidden).length;
  const filter = document.getElementById("filter"), found = {};
  const commands = [...document.querySelectorAll("#results tbody tr")].map(r => [r.cells[1].textContent,
    r.querySelector("td.rerun code").textContent, r.querySelector("td.settings").textContent, r.cells[4].textContent]);
  for (const words of ["BOX.stl", "failed mesh", "ball zzz", ""]) {
    filter.value = words; filter.dispatchEvent(new Event("input"));
    found[words] = {rows: rows(), figures: figures()};
  }
  const button = document.querySelector("button.copy");
  button.click();
  document.body.insertAdjacentHTML("beforeend", `<pre id="probe">${JSON.stringify({found, commands,
    selected: getSelection().toString(), label: button.textContent})}</pre>`);
});</script>"""


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (apt-get install chromium) for the browser test")
def test_the_gallery_filters_and_its_rerun_commands_run_just_that_item(first_run, meshes):
    out, items, _ = first_run
    probe = out / "probe_filter.html"
    probe.write_text((out / "index.html").read_text().replace("</body>", FILTER_PROBE + "</body>"))
    dom = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                          "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=60).stdout
    found = json.loads(dom.rsplit('<pre id="probe">', 1)[1].split("</pre>")[0])
    by_name = {Path(item).name: item for item in items}
    assert found["found"]["BOX.stl"] == {"rows": [by_name["box.stl"]], "figures": 1}
    assert found["found"]["failed mesh"] == {"rows": [by_name["bad.obj"]], "figures": 0}
    assert found["found"]["ball zzz"] == {"rows": [], "figures": 0}
    # One row per item (an item run again, as the retry test does, keeps its row).
    assert found["found"][""] == {"rows": list(dict.fromkeys(r["item"] for r in lines(out))), "figures": 3}
    assert found["selected"] == found["commands"][0][1] and found["label"] in ("copied", "selected: press Ctrl-C")
    records = {r["item"]: r for r in lines(out)}
    for item, command, settings, train_s in found["commands"]:
        record = records[item]
        assert "steps=4" in settings and "blend=False" in settings
        if record["status"] == "done":
            assert train_s == f'{record["metrics"]["train_s"]:.1f}' and 0 < float(train_s)
        # The command names the same item with the same settings: the slug, a hash of both, agrees.
        argv = shlex.split(command)
        assert argv[:2] == [sys.executable, str(Path(cli.ROOT) / "scripts" / "batch.py")]
        _, args = cli.parse_args(argv[2:])
        defaults = Settings(style=args.style, paths=args.paths, steps=args.steps, resolution=args.resolution,
                            seed=args.seed, up=args.up, blend=not args.no_blend)
        [again] = parse_items(args.items, defaults)
        assert again.slug == record["slug"] and Path(args.out) == out.resolve()
    done_command = next(c for item, c, _, _ in found["commands"] if records[item]["status"] == "done")
    run = subprocess.run(shlex.split(done_command), capture_output=True, text=True, timeout=300, cwd="/")
    assert run.returncode == 0 and "1 of 1 items already done, skipped" in run.stdout, run.stderr


def test_step_reports_are_the_first_the_last_and_one_per_interval_between():
    """A small item's steps take milliseconds: a report per step would flood the driver's
    progress actor, so the worker passes on one per ``REPORT_EVERY_S`` (steps 0.2 s apart,
    0.5 s: every third) and always the first and the last."""
    from batch import worker

    clock = iter(0.2 * k for k in range(1, 11))
    heard = []
    step = worker._every(0.5, lambda *state: heard.append(state[0]), clock=lambda: next(clock))
    for k in range(1, 11):
        step(k, 10, 0.0, "settling")
    assert heard == [1, 4, 7, 10]


def test_a_mesh_items_materials_reach_its_guidance(tmp_path):
    """A glTF of two parts in two materials: the batch's guidance labels the faces by part and
    draws the border between them."""
    from batch.worker import guidance_of
    from trimesh.visual.material import PBRMaterial

    cap, body = (trimesh.creation.icosphere(3) for _ in range(2))
    up = cap.triangles_center[:, 2] > 0.5
    cap.update_faces(up), body.update_faces(~up)
    for part, name in ((cap, "paint"), (body, "skin")):
        part.remove_unreferenced_vertices()
        part.visual = trimesh.visual.TextureVisuals(material=PBRMaterial(name=name, baseColorFactor=[200, 90, 40, 255]))
    path = tmp_path / "painted.glb"
    trimesh.Scene([cap, body]).export(path)
    guidance, mesh, _ = guidance_of(Item(str(path), Settings()))
    assert sorted(np.bincount(guidance.face_groups).tolist()) == sorted([len(cap.faces), len(body.faces)])
    ring = np.concatenate(guidance.ridges) @ guidance.transform[:3, :3].T + guidance.transform[:3, 3]
    # The cap's rim, where the parts meet, within the staircase of the triangles it follows.
    assert len(ring) and np.abs(ring[:, 2] - 0.5).max() < 0.5 * cap.edges_unique_length.mean()
