"""Mesh files and the demo's command line refuse bad input with the message alone (issue 14
items 1, 13, 16): the demo runs as a subprocess, as `make demo` does."""
import contextlib
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from core.meshfile import MeshFileError, MeshFileWarning, load_mesh_file

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TETRA = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 2\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\n"


def write(path, text):
    path.write_text(text)
    return path


def test_non_finite_vertices_are_dropped_with_a_warning_naming_how_many(tmp_path):
    path = write(tmp_path / "nan.obj", TETRA + "v nan 0 0\nv 0 inf 0\nf 1 2 5\nf 2 3 6\n")
    with pytest.warns(MeshFileWarning, match="2 of 6 vertices are NaN or Inf; dropped them and the 2 faces"):
        mesh = load_mesh_file(path)
    assert mesh.vertices.shape == (4, 3) and len(mesh.faces) == 4


def test_a_y_up_file_is_turned_to_blender_z_up(tmp_path):
    path = write(tmp_path / "tall.obj", TETRA)
    z_up, y_up = load_mesh_file(path), load_mesh_file(path, up="Y")
    assert np.ptp(z_up.vertices, axis=0).tolist() == [1.0, 1.0, 2.0]
    assert np.ptp(y_up.vertices, axis=0).tolist() == [1.0, 2.0, 1.0]  # OBJ's -Z forward is Blender's +Y
    assert y_up.is_volume and y_up.volume == pytest.approx(z_up.volume)


def test_a_files_materials_reach_its_faces_as_labels(tmp_path):
    """An OBJ whose faces ``usemtl`` two materials (one of them twice, apart): each face keeps
    its material's label; one material, or none, gives no labels."""
    (tmp_path / "two.mtl").write_text("newmtl skin\nKd 1 0.8 0.6\nnewmtl paint\nKd 0 0 1\n")
    faces = ["f 1 3 2", "f 1 2 4", "f 2 3 4", "f 1 4 3"]
    text = "mtllib two.mtl\n" + TETRA.split("f ")[0] + "usemtl skin\n" + "\n".join(faces[:2]) + \
        "\nusemtl paint\n" + faces[2] + "\nusemtl skin\n" + faces[3] + "\n"
    mesh = load_mesh_file(write(tmp_path / "two.obj", text))
    labels = mesh.face_attributes["material"]
    centres = mesh.triangles_center
    paint = labels == labels[np.argmax(centres.sum(1))]  # face 2 3 4: the one off the axes' planes
    assert paint.sum() == 1 and len(set(labels[~paint].tolist())) == 1
    assert "material" not in load_mesh_file(write(tmp_path / "plain.obj", TETRA)).face_attributes


def test_a_files_vertex_colours_reach_each_face_corner(tmp_path):
    """A PLY with vertex colours: each face corner keeps the colour of the vertex it sits on."""
    import trimesh

    box = trimesh.creation.box()
    colours = (np.arange(len(box.vertices))[:, None] * [30, 7, 11] % 256).astype(np.uint8)
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.hstack([colours, np.full((8, 1), 255, np.uint8)]))
    box.export(tmp_path / "box.ply")
    mesh = load_mesh_file(tmp_path / "box.ply")
    expected = {tuple(np.round(box.vertices[v], 6)): colours[v] / 255.0 for v in range(8)}
    got = mesh.face_attributes["colors"]
    for face, corners in zip(mesh.faces, got):
        for v, rgb in zip(face, corners):
            np.testing.assert_allclose(rgb, expected[tuple(np.round(mesh.vertices[v], 6))], atol=1e-9)
    assert "colors" not in load_mesh_file(write(tmp_path / "plain.obj", TETRA)).face_attributes


@pytest.mark.parametrize("text, message", [
    ("hello", "holds no triangle mesh|not a mesh file"), ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "not a mesh file"),
    ("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "no face has only finite vertices"),
])
def test_unusable_mesh_files_are_a_mesh_file_error(tmp_path, text, message):
    with pytest.warns(MeshFileWarning) if "nan" in text else contextlib.nullcontext():
        with pytest.raises(MeshFileError, match=message):
            load_mesh_file(write(tmp_path / "bad.obj", text))
    with pytest.raises(MeshFileError, match="does not exist"):
        load_mesh_file(tmp_path / "none.obj")
    with pytest.raises(MeshFileError, match="up axis"):
        load_mesh_file(tmp_path / "bad.obj", up="X")


def demo(*args, tmp_path):
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "demo.py"), "--quiet", "--no-blend",
                           "--out", str(tmp_path / "out"), *args], capture_output=True, text=True, timeout=300,
                          cwd=ROOT)


@pytest.mark.parametrize("args, message", [
    (["--paths", "0"], r"n_paths must be an integer in \[1, 4096\], got 0"),
    (["--steps", "0"], r"steps must be an integer >= 1, got 0"),
    (["--steps", "-5"], r"steps must be an integer >= 1, got -5"),
    (["--resolution", "10000"], r"resolution must be an integer in \[16, 1024\], got 10000"),
    (["--segments", "9"], r"segments must be an integer in \[1, 8\], got 9"),
    (["--detail", "0.9"], r"detail must be"),
    (["--mesh", "missing.obj"], r"mesh file missing.obj does not exist"),
    (["--mesh", "scripts"], r"--mesh scripts is a folder, not a mesh file"),
    (["--style", "icon", "--segments", "8"], r"--segments is for sketches; an icon's loops are always 4 cubics"),
])
def test_demo_input_errors_print_the_message_alone_and_exit_2(tmp_path, args, message):
    proc = demo(*args, tmp_path=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and re.search(message, proc.stderr), proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


@pytest.mark.parametrize("out, message", [("file", r"--out .*file is a file, not a folder"),
                                          ("/proc/demo", r"cannot write the --out metrics file /proc/demo/metrics.json")])
def test_demo_refuses_an_out_it_cannot_write_into(tmp_path, out, message):
    (tmp_path / "file").write_text("x")
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "demo.py"), "--quiet", "--no-blend",
                           "--steps", "1", "--out", str(tmp_path / out) if out == "file" else out],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and re.search(message, proc.stderr), proc.stderr


@pytest.mark.parametrize("args, message", [
    (["--resolution", "8"], r"--resolution must be in \[32, 1024\] \(the Resolution setting\), got 8"),
    (["--seed", "-7"], r"--seed must be in \[0, 2147483647\] \(the Seed setting\), got -7"),
    (["--paths", "5000"], r"--paths must be in \[1, 4096\] \(the Paths setting\), got 5000"),
    (["--mesh", "scripts"], r"--mesh scripts is a folder"),
])
def test_the_headless_script_refuses_what_blender_would_clamp(tmp_path, args, message):
    """Refused with exit 2 before any work, where Blender's settings would clamp silently."""
    pytest.importorskip("bpy")
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "generate_headless.py"), *args,
                           "--out", str(tmp_path / "x.blend")], capture_output=True, text=True, timeout=300, cwd=ROOT)
    report = json.loads([line for line in proc.stdout.splitlines() if line.startswith("{")][-1])
    assert proc.returncode == 2 and not report["ok"] and re.search(message, report["error"]), proc.stdout
    assert not (tmp_path / "x.blend").exists()


def test_a_textured_file_keeps_its_texture_for_the_guidance(tmp_path):
    """A glTF sphere whose texture is red on one half and white on the other: the loaded mesh
    keeps the texture, an icon fills with both colours and a sketch draws their border."""
    import trimesh
    from PIL import Image

    from core.guidance.mesh import MeshGuidance

    sphere = trimesh.creation.uv_sphere(count=[32, 32])
    lon = np.arctan2(sphere.vertices[:, 1], sphere.vertices[:, 0])
    lat = np.arcsin(np.clip(sphere.vertices[:, 2], -1.0, 1.0))
    uv = np.stack([(lon + np.pi) / (2 * np.pi), (lat + np.pi / 2) / np.pi], 1)
    image = np.full((32, 64, 3), 255, np.uint8)
    image[:, :32] = [255, 0, 0]
    sphere.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    sphere.export(tmp_path / "half.glb")
    mesh = load_mesh_file(tmp_path / "half.glb")
    assert mesh.visual.kind == "texture"
    fills = np.unique(MeshGuidance(mesh, style="icon")._face_color.round(2), axis=0)
    assert [1.0, 0.0, 0.0] in fills.tolist() and [1.0, 1.0, 1.0] in fills.tolist()
    sketch = MeshGuidance(mesh)
    assert len(np.unique(sketch.face_groups)) == 2 and len(sketch.ridges) >= 1
