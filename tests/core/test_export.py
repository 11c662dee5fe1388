"""core.vector.svg: SVG checked against resvg renders and the exact projection; core.training.artifact files."""
import io
import json
import re
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
import torch
from PIL import Image

from core.camera import Camera, orbit_camera
from core.training.artifact import ARTIFACT_VERSION, Artifact, ArtifactError, load_artifact, save_artifact
from core.vector.paths import VectorArt, random_init
from core.vector.raster import render
from core.vector.svg import to_svg, to_svg_sequence

resvg_py = pytest.importorskip("resvg_py")
NS = "{http://www.w3.org/2000/svg}"
CAM = Camera.look_at((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.5, 128, 96)


def rasterize_svg(svg: str) -> np.ndarray:
    png = resvg_py.svg_to_bytes(svg_string=svg, background="#ffffff")
    return np.asarray(Image.open(io.BytesIO(bytes(png))).convert("RGB"), dtype=np.float64) / 255.0


def parse_path(d: str):
    """The pieces of an SVG path's d (M/L/C/Z, absolute) as lists of control points."""
    tokens = re.findall(r"[MLCZ]|-?\d+(?:\.\d+)?(?:e-?\d+)?", d)
    pieces, pos, start, i = [], None, None, 0
    while i < len(tokens):
        cmd = tokens[i]
        i += 1
        if cmd == "Z":
            pieces.append(np.array([pos, start]))
            pos = start
            continue
        n = {"M": 1, "L": 1, "C": 3}[cmd]
        pts = np.array(tokens[i:i + 2 * n], dtype=np.float64).reshape(n, 2)
        i += 2 * n
        if cmd == "M":
            pos = start = pts[0]
        else:
            pieces.append(np.vstack([pos[None], pts]))
            pos = pts[-1]
    return pieces


def dense(pieces, k=400):
    """Dense polyline through every piece (cubics and lines)."""
    s = np.linspace(0.0, 1.0, k)[:, None]
    out = []
    for q in pieces:
        if len(q) == 2:
            out.append((1 - s) * q[0] + s * q[1])
        else:
            out.append((1 - s) ** 3 * q[0] + 3 * (1 - s) ** 2 * s * q[1] + 3 * (1 - s) * s ** 2 * q[2] + s ** 3 * q[3])
    return out


def distance_to_polylines(points, polylines):
    best = np.full(len(points), np.inf)
    for line in polylines:
        a, b = line[:-1], line[1:]
        ab = b - a
        t = np.clip(((points[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0, 1)
        d = np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(1)
        best = np.minimum(best, d)
    return best


def paths_of(svg: str):
    return ET.fromstring(svg).findall(f"{NS}path")


def iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


@pytest.mark.parametrize("seed", [0, 1])
def test_svg_matches_the_rasteriser_for_random_sketches(seed):
    cam = orbit_camera(3.5, 40.0 * seed, 75, 0.55, 512, 512)
    art = random_init(40, "sketch", torch.Generator().manual_seed(seed), scale=25.0)
    ref = 1.0 - rasterize_svg(to_svg(art, cam)).mean(-1)
    ours = 1.0 - render(art, cam).mean(0).numpy()
    assert iou(ref > 0.5, ours > 0.5) >= 0.9


@pytest.mark.parametrize("seed", [0, 1])
def test_svg_matches_the_rasteriser_for_random_icons(seed):
    cam = orbit_camera(3.5, 60.0 * seed, 70, 0.55, 512, 512)
    art = random_init(24, "icon", torch.Generator().manual_seed(seed), scale=3.0)
    black = VectorArt(art.points, "icon", torch.tensor([[0.0, 0.0, 0.0, 1.0]]).repeat(24, 1))
    ref = 1.0 - rasterize_svg(to_svg(black, cam)).mean(-1)
    ours = 1.0 - render(black, cam).mean(0).numpy()
    assert iou(ref > 0.5, ours > 0.5) >= 0.97
    # with colours: the same far-to-near order in both
    diff = np.abs(rasterize_svg(to_svg(art, cam)) - render(art, cam).permute(1, 2, 0).numpy())
    assert diff.mean() < 0.01


def close_up_curve():
    # from 0.5 to 6 units in front of the camera, bending sideways and up
    pts = torch.tensor([[[-0.3, -3.5, -0.2], [0.6, -3.0, 0.4], [-0.6, 0.0, 0.5], [0.4, 2.0, -0.3]]],
                       dtype=torch.float64)
    return VectorArt(pts, "sketch", stroke_width=2.0)


def test_svg_follows_the_exact_projection_where_control_point_projection_fails():
    art, tol = close_up_curve(), 0.25
    exact, depth = CAM.project(art.sample(3000)[0].numpy())
    assert depth.min() > 0.4 and depth.max() > 5.0
    pieces = parse_path(paths_of(to_svg(art, CAM, tolerance_px=tol))[0].get("d"))
    assert len(pieces) > 1  # the cubic had to be split
    assert distance_to_polylines(exact, dense(pieces)).max() <= tol + 1e-3
    # the paper's shortcut: the 2D cubic of the projected control points
    ctrl2d, _ = CAM.project(art.points[0].numpy())
    assert distance_to_polylines(exact, dense([ctrl2d])).max() > 10 * tol


def test_one_element_per_path_with_ids_colours_and_view_box():
    art = random_init(5, "sketch", torch.Generator().manual_seed(3), scale=20.0, stroke_width=3.0)
    art.colors[2] = torch.tensor([1.0, 0.0, 0.5, 0.6])
    root = ET.fromstring(to_svg(art, CAM))
    assert root.get("viewBox") == "0 0 128 96" and root.get("width") == "128" and root.get("height") == "96"
    els = paths_of(to_svg(art, CAM))
    assert [e.get("id") for e in els] == [f"path-{i}" for i in range(5)]
    assert [e.get("data-path") for e in els] == [str(i) for i in range(5)]
    e = els[2]
    assert (e.get("stroke"), e.get("stroke-opacity"), e.get("stroke-width")) == ("#ff0080", "0.6", "3")
    assert (e.get("fill"), e.get("stroke-linecap"), e.get("stroke-linejoin")) == ("none", "round", "round")


def test_hidden_paths_fade_or_disappear():
    art = random_init(4, "sketch", torch.Generator().manual_seed(5), scale=20.0)
    vis = np.array([True, False, True, False])
    els = paths_of(to_svg(art, CAM, visible=vis, hidden_opacity=0.3))
    assert [e.get("opacity") for e in els] == [None, "0.3", None, "0.3"]
    assert [e.get("id") for e in paths_of(to_svg(art, CAM, visible=vis, hidden_opacity=0.0))] == ["path-0", "path-2"]
    with pytest.raises(ValueError, match="visible"):
        to_svg(art, CAM, visible=np.ones(3, bool))
    with pytest.raises(ValueError, match="tolerance"):
        to_svg(art, CAM, tolerance_px=0.0)
    with pytest.raises(ValueError, match="hidden_opacity"):
        to_svg(art, CAM, hidden_opacity=1.5)
    art.points.data[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        to_svg(art, CAM)


def test_a_fill_takes_the_majority_verdict_of_its_samples():
    icons = random_init(3, "icon", torch.Generator().manual_seed(1), scale=3.0)
    verdict = np.zeros((3, 10), bool)
    verdict[0, :7] = True   # mostly visible
    verdict[1, :3] = True   # mostly hidden
    els = {e.get("id"): e for e in paths_of(to_svg(icons, CAM, visible=verdict))}
    assert sorted(els) == ["path-0", "path-1", "path-2"]  # fills are never split
    assert [els[f"path-{i}"].get("opacity") for i in range(3)] == [None, "0.2", "0.2"]


def test_per_sample_visibility_splits_a_stroke_where_the_verdict_changes():
    art = close_up_curve()
    k = 32
    verdict = np.zeros((1, k), bool)
    verdict[0, :12] = True
    els = paths_of(to_svg(art, CAM, visible=verdict))
    assert [(e.get("id"), e.get("data-path"), e.get("opacity")) for e in els] == \
        [("path-0-0", "0", None), ("path-0-1", "0", "0.2")]
    first, second = (parse_path(e.get("d")) for e in els)
    # the cut lies half-way between samples 11 and 12 of VectorArt.sample(32), and both parts meet there
    u_cut = 0.5 * (11 + 12) / (k - 1)
    cut_xy, _ = CAM.project(art._evaluate(torch.tensor([u_cut], dtype=torch.float64))[0].numpy())
    assert np.allclose(first[-1][-1], cut_xy[0], atol=2e-3) and np.allclose(second[0][0], cut_xy[0], atol=2e-3)


def test_icons_are_filled_even_odd_far_to_near():
    loops = []
    for y in (0.0, 1.5, -1.0):  # depths 4, 5.5, 3
        ang = np.arange(12) / 12 * 2 * np.pi
        loops.append(np.stack([0.5 * np.cos(ang), np.full(12, y), 0.5 * np.sin(ang)], -1))
    art = VectorArt(torch.tensor(np.stack(loops)), "icon")
    els = paths_of(to_svg(art, CAM))
    assert [e.get("id") for e in els] == ["path-1", "path-0", "path-2"]
    assert all(e.get("fill-rule") == "evenodd" and e.get("d").endswith("Z") for e in els)


def test_paths_are_clipped_at_the_near_plane():
    cam = Camera.look_at((0.0, -1.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.8, 64, 64)
    pts = torch.tensor([[[0.1, 2.0, 0.05], [0.1, 0.0, 0.05], [0.1, -2.0, 0.05], [0.1, -4.0, 0.05]],
                        [[0.0, -2.0, 0.0], [0.1, -2.5, 0.0], [0.2, -3.0, 0.0], [0.3, -3.0, 0.1]]],
                       dtype=torch.float64)
    svg = to_svg(VectorArt(pts, "sketch"), cam)
    els = paths_of(svg)
    assert [e.get("id") for e in els] == ["path-0"]  # path 1 lies wholly behind the camera
    pieces = parse_path(els[0].get("d"))
    assert all(np.all(np.isfinite(q)) for q in pieces)
    art0 = VectorArt(pts[:1], "sketch")
    xy, depth = cam.project(art0.sample(2000)[0].numpy())
    keep = depth > 0.05
    assert distance_to_polylines(xy[keep], dense(pieces)).max() <= 0.25 + 1e-3


def test_a_fill_around_the_camera_is_closed_along_the_near_plane_in_both_outputs():
    cam = Camera.look_at((0.0, -1.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.8, 96, 96)
    ang = np.arange(12) / 12 * 2 * np.pi  # a floor loop below the eye, the camera at its centre
    loop = np.stack([2.0 * np.cos(ang) + 0.3, 2.0 * np.sin(ang) - 1.0, np.full(12, -0.1)], -1)
    art = VectorArt(torch.tensor(loop[None]), "icon", torch.tensor([[0.1, 0.2, 0.8, 1.0]]))
    ref = rasterize_svg(to_svg(art, cam))
    ours = render(art, cam).permute(1, 2, 0).numpy()
    assert np.abs(ref - ours).mean() < 0.01
    assert ours[80, 48, 2] > 0.7 and ours[80, 48, 0] < 0.2 and np.all(ours[10, :] == 1.0)  # floor filled, sky empty


@pytest.mark.parametrize("style", ["sketch", "icon"])
def test_a_camera_inside_the_art_gives_the_same_picture_in_both_outputs(style):
    # many paths cross the near plane; the clipped SVG and the clipped raster must agree
    cam = Camera.look_at((0.05, 0.02, 0.01), (1.0, 0.3, 0.1), (0.0, 0.0, 1.0), 1.2, 160, 160)
    gen = torch.Generator().manual_seed(7)
    if style == "sketch":
        d = torch.randn((48, 4, 3), generator=gen, dtype=torch.float64)
        art = VectorArt(d / d.norm(dim=-1, keepdim=True) * torch.rand((48, 4, 1), generator=gen) ** (1 / 3))
    else:
        art = random_init(32, "icon", gen, scale=3.0)
    ref = rasterize_svg(to_svg(art, cam))
    ours = render(art, cam).permute(1, 2, 0).numpy()
    if style == "sketch":
        assert iou(ref.mean(-1) < 0.5, ours.mean(-1) < 0.5) >= 0.9
    else:
        assert np.abs(ref - ours).mean() < 0.01


def test_svg_sequence_writes_one_file_per_camera(tmp_path):
    art = random_init(3, "sketch", torch.Generator().manual_seed(1), scale=20.0)
    cams = [orbit_camera(3.5, az, 80, 0.55, 64, 64) for az in (0, 90, 180)]
    files = to_svg_sequence(art, cams, [None, np.array([True, False, True]), None], tmp_path / "seq")
    assert [f.name for f in files] == ["view_0000.svg", "view_0001.svg", "view_0002.svg"]
    assert files[1].read_text() == to_svg(art, cams[1], np.array([True, False, True]))
    with pytest.raises(ValueError, match="visibilities"):
        to_svg_sequence(art, cams, [None], tmp_path / "bad")


# -- artifacts ----------------------------------------------------------------------------

def make_artifact():
    import trimesh

    from core.gaussians import from_mesh
    from core.visibility import ImportanceField

    art = random_init(6, "icon", torch.Generator().manual_seed(0))
    field = ImportanceField(hidden=(8, 4), seed=2).to_dict()
    gaussians = from_mesh(trimesh.creation.box(), n=40, generator=torch.Generator().manual_seed(0)).to_numpy()
    return Artifact(art=art, field=field, gaussians=gaussians,
                    config={"prompt": "a cat", "steps": 10}, step=7,
                    history=[{"step": 1, "loss": 0.5}], transform=np.diag([2.0, 2.0, 2.0, 1.0]),
                    extra={"note": "x", "mask": np.array([True, False])})


def test_artifact_round_trip(tmp_path):
    a = make_artifact()
    save_artifact(tmp_path / "run.npz", a)
    b = load_artifact(tmp_path / "run.npz")
    assert torch.equal(a.art.points, b.art.points) and torch.equal(a.art.colors, b.art.colors)
    assert (b.art.style, b.art.stroke_width) == ("icon", a.art.stroke_width)
    assert b.field["config"] == a.field["config"]
    for name, value in a.field["state"].items():
        assert np.array_equal(b.field["state"][name], np.asarray(value))
    for name, value in a.gaussians.items():
        assert (b.gaussians[name] is None) if value is None else np.array_equal(b.gaussians[name], value)
    assert (b.config, b.step, b.history) == (a.config, 7, a.history)
    assert np.array_equal(b.transform, a.transform)
    assert b.extra["note"] == "x" and np.array_equal(b.extra["mask"], [True, False])
    empty = Artifact(art=a.art)
    save_artifact(tmp_path / "empty.npz", empty)
    c = load_artifact(tmp_path / "empty.npz")
    assert c.field is None and c.gaussians is None and np.array_equal(c.transform, np.eye(4))


def rewrite_meta(src, dst, change):
    with np.load(src) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(arrays["__meta__"].tobytes())
    change(meta, arrays)
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    with open(dst, "wb") as fh:
        np.savez(fh, **arrays)


def test_artifact_errors_name_the_problem(tmp_path):
    good = tmp_path / "good.npz"
    save_artifact(good, make_artifact())
    with pytest.raises(ArtifactError, match="no artifact file"):
        load_artifact(tmp_path / "missing.npz")
    rewrite_meta(good, tmp_path / "old.npz", lambda m, a: m.update(version=ARTIFACT_VERSION - 1 or 99))
    with pytest.raises(ArtifactError, match="version"):
        load_artifact(tmp_path / "old.npz")
    rewrite_meta(good, tmp_path / "nokey.npz", lambda m, a: a.pop("art/points"))
    with pytest.raises(ArtifactError, match="missing"):
        load_artifact(tmp_path / "nokey.npz")
    data = good.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match="damaged|truncated"):
        load_artifact(tmp_path / "cut.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ArtifactError, match="not a readable artifact"):
        load_artifact(tmp_path / "text.npz")
    np.savez(tmp_path / "plain.npz", x=np.ones(3))
    with pytest.raises(ArtifactError, match="not a dream3dvg artifact"):
        load_artifact(tmp_path / "plain.npz")
    with zipfile.ZipFile(tmp_path / "zip.npz", "w") as z:
        z.writestr("readme.txt", "hi")
    with pytest.raises(ArtifactError):
        load_artifact(tmp_path / "zip.npz")
    assert issubclass(ArtifactError, ValueError)
    with pytest.raises(ValueError, match="JSON"):
        save_artifact(tmp_path / "bad.npz", Artifact(art=make_artifact().art, config={"x": object()}))


def test_an_artifact_whose_transform_holds_nan_is_refused(tmp_path):
    """Issue 14 item 6: load_artifact checks the transform as save_artifact does."""
    good = tmp_path / "good.npz"
    save_artifact(good, make_artifact())
    rewrite_meta(good, tmp_path / "nan.npz", lambda m, a: a["transform"].__setitem__((0, 3), np.nan))
    with pytest.raises(ArtifactError, match="transform must be a finite 4x4 matrix"):
        load_artifact(tmp_path / "nan.npz")
    rewrite_meta(good, tmp_path / "list.npz", lambda m, a: m.update(art=[1, 2]))
    with pytest.raises(ArtifactError, match="wrong structure"):
        load_artifact(tmp_path / "list.npz")


def test_a_fill_only_icon_exports_and_round_trips(tmp_path):
    """Issue 14 item 14: an icon with stroke width 0 is a fill without a stroke."""
    art = random_init(3, "icon", torch.Generator().manual_seed(1), stroke_width=0.0)
    cam = orbit_camera(4.0, 20.0, 70.0, 0.6, 64, 64)
    assert float(render(art, cam).min()) < 1.0 and "<path" in to_svg(art, cam)
    save_artifact(tmp_path / "fill.npz", Artifact(art=art))
    assert load_artifact(tmp_path / "fill.npz").art.stroke_width == 0.0
