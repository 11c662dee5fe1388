"""Property-based fuzzing of everything that reads user input (issue 14): configs, splat
PLYs, artifacts, checkpoints and mesh files. Every input either loads or raises the
loader's documented error (a ValueError subclass) with a message naming the problem; never
another exception, never a hang. Examples are bounded and derandomised, so the run is the
same every time; ``pytest tests/core/test_fuzz.py -s`` prints how many cases each tried."""
from __future__ import annotations

import contextlib
import io
import json
import signal
import warnings
from collections import Counter

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.gaussians import Gaussians
from core.gaussians.ply import PlyFormatError, load_ply, save_ply
from core.guidance.mesh import MeshGuidance
from core.meshfile import MeshFileError, MeshFileWarning, load_mesh_file
from core.training.artifact import Artifact, ArtifactError, load_artifact, save_artifact
from core.training.trainer import GenerateConfig, _Run, generate
from core.vector.losses import build_loss
from core.vector.paths import random_init
from core.visibility import ImportanceField

torch.set_num_threads(2)
TRIED: Counter = Counter()   # cases per loader
LOADED: Counter = Counter()  # of those, the ones that loaded (the rest were refused)
FUZZ = settings(max_examples=150, deadline=5000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])


@pytest.fixture(scope="module", autouse=True)
def report_counts():
    yield
    counts = {name: {"tried": n, "loaded": LOADED[name], "refused": n - LOADED[name]}
              for name, n in sorted(TRIED.items())}
    print("\nfuzz cases per loader:", json.dumps(counts, indent=1))


@contextlib.contextmanager
def bounded(seconds: float = 20.0):
    """Fail instead of hanging: SIGALRM interrupts an input that runs past ``seconds``."""
    def hung(*_):
        raise TimeoutError(f"an input took more than {seconds} s")
    previous = signal.signal(signal.SIGALRM, hung)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def loads_or_refuses(loader: str, error: type, call, names=()):
    """Run ``call``; only ``error`` may come out, with a message (naming one of ``names``)."""
    TRIED[loader] += 1
    with bounded():
        try:
            result = call()
            LOADED[loader] += 1
            return result
        except error as exc:
            message = str(exc)
            assert message.strip(), f"{loader}: {type(exc).__name__} without a message"
            if names:
                assert any(str(n) in message or repr(n) in message for n in names), \
                    f"{loader}: {message!r} names none of {names}"
            return None


# -- GenerateConfig.from_dict ---------------------------------------------------------------

FIELDS = sorted(GenerateConfig().to_dict())
CAMERA_KEYS = ["radius_start", "fov_range", "every", "eye_jitter", "polar_range", "zoom"]
scalars = st.one_of(st.none(), st.booleans(), st.integers(-2 ** 70, 2 ** 70), st.integers(-3, 5000),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                    st.sampled_from(["sketch", "icon", "mesh", "cpu", "cuda:0", "lines", "structure"]))
values = st.one_of(scalars, st.lists(scalars, max_size=3),
                   st.dictionaries(st.sampled_from(CAMERA_KEYS), st.one_of(scalars, st.lists(scalars, max_size=3)),
                                   max_size=3))


@FUZZ
@given(st.dictionaries(st.one_of(st.sampled_from(FIELDS), st.text(max_size=6)), values, max_size=6))
def test_fuzz_config_from_dict(d):
    config = loads_or_refuses("GenerateConfig.from_dict", ValueError, lambda: GenerateConfig.from_dict(d),
                              names=list(d) or ["GenerateConfig"])
    if config is not None:
        assert GenerateConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


# -- core.gaussians.ply.load_ply ----------------------------------------------------------------------

SPLAT_NAMES = ["x", "y", "z", "nx", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
               "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
SH_DEGREE_1 = [f"f_rest_{i}" for i in range(9)]
PLY_TYPES = {"float": "<f4", "double": "<f8", "uchar": "u1", "int": "<i4", "short": "<i2"}
numbers = st.one_of(*[st.floats(0.25, 4, width=32)] * 6, st.floats(-5, 5, width=32),  # non-zero: quaternions
                    st.floats(allow_nan=True, allow_infinity=True, width=32), st.integers(-300, 300))


@st.composite
def ply_files(draw) -> bytes:
    """A PLY file with a random header (format, elements, properties and their types), a
    declared count that may disagree with the body, and random values."""
    # Repeated choices weigh the draws towards files that get past the header.
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian"] * 3 + ["binary_big_endian", "nonsense"]))
    if draw(st.sampled_from([True, True, False])):  # a full splat: the body is what is fuzzed
        names = SPLAT_NAMES + draw(st.sampled_from([[], [], SH_DEGREE_1, ["red"], SH_DEGREE_1[:4]]))
    else:
        names = draw(st.lists(st.sampled_from(SPLAT_NAMES + SH_DEGREE_1 + ["red", "f_rest_44", "packed_position"]),
                              max_size=18, unique=True))
    types = [draw(st.sampled_from(["float"] * 8 + list(PLY_TYPES))) for _ in names]
    rows = draw(st.sampled_from([1, 2, 3, 6, 0]))
    declared = draw(st.sampled_from([rows] * 6 + [0, rows + 1, 10 ** 12, -1]))
    element = draw(st.sampled_from(["vertex"] * 6 + ["face", "chunk"]))
    header = [f"ply", f"format {fmt} 1.0", f"element {element} {declared}"]
    header += [f"property {t} {n}" for t, n in zip(types, names)]
    if draw(st.sampled_from([False, False, True])):
        header.insert(draw(st.integers(1, len(header))), draw(st.sampled_from(
            ["comment hi", "property float x", "element face 1", "property list uchar int vertex_indices",
             "obj_info x", "end_header", "garbage line"])))
    table = [[draw(numbers) for _ in names] for _ in range(rows)]
    body = b""
    if fmt == "ascii" or fmt == "nonsense":
        body = "".join(" ".join(str(v) for v in row) + "\n" for row in table).encode()
    elif names:
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, PLY_TYPES[t].replace("<", order)) for n, t in zip(names, types)])
        data = np.zeros(rows, dtype=dtype)
        for i, row in enumerate(table):
            for n, v in zip(names, row):
                with np.errstate(all="ignore"):
                    data[n][i] = np.asarray(v).astype(data.dtype[n], casting="unsafe")
        body = data.tobytes()
    cut = draw(st.integers(0, len(body)))
    body = body[:cut] if draw(st.sampled_from([False, False, True])) else body
    return ("\n".join(header) + "\nend_header\n").encode() + body


@FUZZ
@given(ply_files())
def test_fuzz_load_ply(tmp_path, data):
    path = tmp_path / "splat.ply"
    path.write_bytes(data)
    g = loads_or_refuses("core.gaussians.ply.load_ply", PlyFormatError, lambda: load_ply(path), names=[str(path)])
    if g is not None:
        g.check_finite()


@pytest.fixture(scope="module")
def splat_file(tmp_path_factory) -> bytes:
    rng = np.random.default_rng(0)
    g = Gaussians.from_numpy({"means": rng.normal(size=(8, 3)), "log_scales": rng.normal(size=(8, 3)) - 3,
                              "quats": rng.normal(size=(8, 4)), "opacity_logits": rng.normal(size=8),
                              "sh_dc": rng.normal(size=(8, 3)), "sh_rest": rng.normal(size=(8, 3, 3))})
    path = tmp_path_factory.mktemp("ply") / "good.ply"
    save_ply(path, g)
    return path.read_bytes()


@FUZZ
@given(st.data())
def test_fuzz_load_ply_byte_damage(tmp_path, splat_file, data):
    path = tmp_path / "damaged.ply"
    path.write_bytes(damage(data, splat_file))
    loads_or_refuses("core.gaussians.ply.load_ply (damaged file)", PlyFormatError, lambda: load_ply(path), names=[str(path)])


def damage(data, blob: bytes) -> bytes:
    """``blob`` with random bytes overwritten, a random cut, or both."""
    blob = bytearray(blob)
    for _ in range(data.draw(st.integers(0, 8))):
        blob[data.draw(st.integers(0, len(blob) - 1))] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        blob = blob[:data.draw(st.integers(0, len(blob)))]
    return bytes(blob)


# -- core.training.artifact.load_artifact --------------------------------------------------------------

def good_artifact() -> Artifact:
    art = random_init(3, "icon", torch.Generator().manual_seed(0))
    rng = np.random.default_rng(0)
    gaussians = {"means": rng.normal(size=(4, 3)), "log_scales": rng.normal(size=(4, 3)) - 3,
                 "quats": rng.normal(size=(4, 4)), "opacity_logits": rng.normal(size=4),
                 "sh_dc": rng.normal(size=(4, 3)), "sh_rest": None}
    return Artifact(art=art, field=ImportanceField(hidden=(8, 4)).to_dict(), gaussians=gaussians,
                    config={"steps": 3}, step=3, history=[{"step": 1}], extra={"mask": np.array([True, False])})


@pytest.fixture(scope="module")
def artifact_arrays(tmp_path_factory) -> dict:
    path = save_artifact(tmp_path_factory.mktemp("art") / "good.npz", good_artifact())
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files}


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10, 10), st.floats(allow_nan=False),
                                     st.text(max_size=5)),
                           lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                   st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                           max_leaves=8)
arrays = st.one_of(st.sampled_from([np.full((4, 4), np.nan), np.eye(3), np.zeros((3, 12, 3)), np.zeros(0),
                                    np.array(["a", "b"]), np.ones((3, 4)), np.zeros((3, 5, 3)), np.eye(4)]),
                   st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=6).map(np.array))
META_KEYS = ["format", "version", "art", "config", "step", "history", "field", "gaussians", "extra"]


@FUZZ
@given(st.data())
def test_fuzz_load_artifact(tmp_path, artifact_arrays, data):
    """A valid artifact with random metadata values, arrays replaced or removed."""
    arrays_now = dict(artifact_arrays)
    meta = json.loads(arrays_now["__meta__"].tobytes())
    for key in data.draw(st.lists(st.sampled_from(META_KEYS), max_size=3)):
        meta[key] = data.draw(json_values)
    for key in data.draw(st.lists(st.sampled_from(sorted(arrays_now)), max_size=2)):
        if data.draw(st.booleans()):
            arrays_now.pop(key, None)
        else:
            arrays_now[key] = data.draw(arrays)
    arrays_now["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    path = tmp_path / "fuzzed.npz"
    with open(path, "wb") as fh:
        np.savez(fh, **arrays_now)
    loads_or_refuses("core.training.artifact.load_artifact", ArtifactError, lambda: load_artifact(path), names=[str(path)])


@FUZZ
@given(st.data())
def test_fuzz_load_artifact_byte_damage(tmp_path, artifact_arrays, data):
    buffer = io.BytesIO()
    np.savez(buffer, **artifact_arrays)
    blob = buffer.getvalue()
    if data.draw(st.booleans()):  # a zip whose members are compressed, so damage hits zlib too
        compressed = io.BytesIO()
        np.savez_compressed(compressed, **artifact_arrays)
        blob = compressed.getvalue()
    path = tmp_path / "damaged.npz"
    path.write_bytes(damage(data, blob))
    loads_or_refuses("core.training.artifact.load_artifact (damaged file)", ArtifactError, lambda: load_artifact(path),
                     names=[str(path)])


def reshaped(data, array: np.ndarray) -> np.ndarray:
    """``array`` as it is, with one axis longer or shorter, one more axis, or NaN/Inf in it."""
    change = data.draw(st.sampled_from(["same", "same", "axis", "extra", "nan", "inf"]))
    if change == "axis" and array.ndim:
        axis = data.draw(st.integers(0, array.ndim - 1))
        shape = list(array.shape)
        shape[axis] = max(0, shape[axis] + data.draw(st.sampled_from([-1, 1])))
        return np.zeros(shape, array.dtype)
    if change == "extra":
        return array[..., None]
    if change in ("nan", "inf") and array.size:
        array = array.copy()
        array.flat[data.draw(st.integers(0, array.size - 1))] = np.nan if change == "nan" else np.inf
    return array


@FUZZ
@given(st.data())
def test_fuzz_artifact_fields(tmp_path, artifact_arrays, data):
    """The field's, the Gaussians' and the transform's arrays reshaped or poisoned: the file
    loads exactly when every array keeps its shape and is finite and the transform is
    invertible (the oracle: the shapes of the good file, numpy's determinant of an integer
    matrix), else ArtifactError names the file."""
    arrays_now = dict(artifact_arrays)
    names = sorted(k for k in arrays_now if k.startswith(("field/", "gaussians/")))
    intact = True
    for key in data.draw(st.lists(st.sampled_from(names), max_size=3, unique=True)):
        arrays_now[key] = reshaped(data, arrays_now[key])
        intact &= arrays_now[key].shape == artifact_arrays[key].shape and bool(np.isfinite(arrays_now[key]).all())
    if data.draw(st.booleans()):
        arrays_now["transform"] = np.array(data.draw(st.lists(st.integers(-1, 1), min_size=16, max_size=16)),
                                           float).reshape(4, 4)
        intact &= round(np.linalg.det(arrays_now["transform"])) != 0
    path = tmp_path / "fields.npz"
    with open(path, "wb") as fh:
        np.savez(fh, **arrays_now)
    loaded = loads_or_refuses("core.training.artifact.load_artifact (fields)", ArtifactError, lambda: load_artifact(path),
                              names=[str(path)])
    assert (loaded is not None) == intact


# -- checkpoints (what generate(resume=...) reads) ---------------------------------------------

CONFIG = dict(n_paths=3, steps=4, batch=1, resolution=32, event_every=1000, preview_size=16, init_points=256,
              init="points")


@pytest.fixture(scope="module")
def cube():
    return MeshGuidance(trimesh.creation.box(), style="sketch")


@pytest.fixture(scope="module")
def checkpoint(cube, tmp_path_factory) -> dict:
    path = tmp_path_factory.mktemp("ckpt") / "good.pt"
    generate(GenerateConfig.from_dict({**CONFIG, "checkpoint_every": 4, "checkpoint_path": str(path)}), cube)
    return torch.load(path, weights_only=True)


@pytest.fixture(scope="module")
def run(cube):
    config = GenerateConfig.from_dict(CONFIG)
    with torch.random.fork_rng():
        return _Run(config, cube, build_loss(config.losses.loss, config.style, None, None, seed=2), torch.device("cpu"))


tensors = st.one_of(st.sampled_from([torch.zeros(3, 4, 3), torch.zeros(3, 5, 3), torch.zeros(3, 4),
                                     torch.full((3, 4, 3), float("nan")), torch.zeros(0), torch.zeros(3, 4, 3,
                                     dtype=torch.int64), torch.ones(5056, dtype=torch.uint8), torch.zeros(2)]),
                    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5).map(torch.tensor))
state_values = st.one_of(json_values, tensors, st.lists(tensors, max_size=2),
                         st.dictionaries(st.text(max_size=6), tensors, max_size=2))


@FUZZ
@given(st.data())
def test_fuzz_checkpoint(tmp_path, checkpoint, run, data):
    """A valid checkpoint with random parts replaced or removed, or its bytes damaged."""
    state = dict(checkpoint)
    for key in data.draw(st.lists(st.sampled_from(sorted(state) + ["extra"]), max_size=3)):
        if data.draw(st.booleans()):
            state.pop(key, None)
        else:
            state[key] = data.draw(state_values)
    path = tmp_path / "fuzzed.pt"
    torch.save(state, path)
    if data.draw(st.booleans()):
        path.write_bytes(damage(data, path.read_bytes()))
    with torch.random.fork_rng():
        loads_or_refuses("trainer checkpoint (resume)", ValueError, lambda: run.load_checkpoint(path),
                         names=[str(path)])
    assert 0 <= run.step <= run.cfg.schedule.steps


@FUZZ
@given(st.data())
def test_fuzz_checkpoint_tensors(tmp_path, checkpoint, run, data):
    """NaN or Inf put into the field's weights or the optimizer's moments: a checkpoint loads
    exactly when none was, else the message names the file and the poisoned tensor."""
    state = dict(checkpoint, field={k: v.clone() for k, v in checkpoint["field"].items()},
                 optimizer={"param_groups": checkpoint["optimizer"]["param_groups"],
                            "state": {i: {k: v.clone() for k, v in moments.items()}
                                      for i, moments in checkpoint["optimizer"]["state"].items()}})
    places = [("field", k) for k in state["field"]] + [("optimizer", i, k) for i, m in state["optimizer"]["state"].items()
                                                        for k in m if k != "step"]
    poisoned = data.draw(st.lists(st.sampled_from(places), min_size=1, max_size=2, unique=True)) \
        if data.draw(st.booleans()) else []
    for place in poisoned:
        tensor = state["field"][place[1]] if place[0] == "field" else state["optimizer"]["state"][place[1]][place[2]]
        tensor.view(-1)[data.draw(st.integers(0, tensor.numel() - 1))] = data.draw(st.sampled_from([np.nan, np.inf]))
    path = tmp_path / "poisoned.pt"
    torch.save(state, path)
    name, before = "trainer checkpoint (poisoned tensors)", LOADED["trainer checkpoint (poisoned tensors)"]
    with torch.random.fork_rng():
        loads_or_refuses(name, ValueError, lambda: run.load_checkpoint(path), names=[str(path)])
    assert (LOADED[name] > before) == (not poisoned)


# -- mesh files and the mesh guidance -----------------------------------------------------------

coordinate = st.one_of(*[st.floats(-3, 3)] * 8, st.sampled_from(["nan", "inf", "-inf", "1e308", "x", "0"]))


@st.composite
def obj_files(draw) -> str:
    n = draw(st.integers(0, 8))
    lines = [f"v {draw(coordinate)} {draw(coordinate)} {draw(coordinate)}" for _ in range(n)]
    for _ in range(draw(st.integers(0, 8))):
        index = st.one_of(st.integers(1, max(n, 1)), st.integers(-n - 1, n + 2))  # mostly valid
        lines.append("f " + " ".join(str(draw(index)) for _ in range(draw(st.sampled_from([3] * 5 + [1, 2, 4, 5])))))
    if draw(st.sampled_from([False, False, True])):
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(
            ["vt 0 0", "vn 0 0 1", "o thing", "usemtl missing", "mtllib none.mtl", "f 1/1/1 2/2/2 3/3/3", "#", "v"])))
    return "\n".join(lines) + "\n"


@FUZZ
@given(obj_files(), st.sampled_from(["Z", "Y"]))
def test_fuzz_mesh_files(tmp_path, text, up):
    path = tmp_path / "mesh.obj"
    path.write_text(text)
    with warnings.catch_warnings():  # the warning itself is tested in test_inputs.py
        warnings.simplefilter("ignore", MeshFileWarning)
        mesh = loads_or_refuses("core.meshfile.load_mesh_file", MeshFileError,
                                lambda: load_mesh_file(path, up), names=[str(path)])
    if mesh is not None:
        assert np.isfinite(mesh.vertices).all() and len(mesh.faces) > 0
        loads_or_refuses("MeshGuidance(mesh)", ValueError, lambda: MeshGuidance(mesh, style="sketch"))


@FUZZ
@given(st.binary(max_size=400), st.sampled_from(["obj", "stl", "ply", "off", "glb"]))
def test_fuzz_mesh_file_bytes(tmp_path, blob, ext):
    path = tmp_path / f"mesh.{ext}"
    path.write_bytes(blob)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshFileWarning)
        loads_or_refuses("core.meshfile.load_mesh_file (random bytes)", MeshFileError,
                         lambda: load_mesh_file(path), names=[str(path)])
