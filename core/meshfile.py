"""Mesh files (any format trimesh reads) for the command-line tools, with the checks the
scene layer makes on Blender meshes: triangles to draw, finite vertices, Blender's Z up."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["load_mesh_file", "MeshFileError", "MeshFileWarning", "UP_AXES"]

UP_AXES = ("Z", "Y")
# Y up -> Z up as Blender's importers convert (forward -Z): (x, y, z) -> (x, -z, y).
_Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class MeshFileError(ValueError):
    """A mesh file that cannot be drawn: missing, unreadable, no triangles."""


class MeshFileWarning(UserWarning):
    """A mesh file read with losses (vertices with NaN or Inf dropped)."""


def load_mesh_file(path, up: str = "Z") -> trimesh.Trimesh:
    """The triangle mesh of ``path`` in Blender's frame. ``up="Y"`` turns a Y-up file (what
    most tools write to OBJ) to Z up. A file of parts in two or more materials (a glTF's
    meshes, an OBJ's ``usemtl`` groups) keeps each face's material as a label in
    ``face_attributes["material"]`` (``MeshGuidance(groups=)`` draws their borders),
    vertex colours become ``face_attributes["colors"]`` (F, 3, 3), RGB per face corner
    (``MeshGuidance(colors=)``), and a file of one textured part keeps its texture.
    Vertices with NaN or Inf are dropped with the faces that use them, and a
    ``MeshFileWarning`` says how many; ``MeshFileError`` otherwise."""
    if up not in UP_AXES:
        raise MeshFileError(f"up axis must be one of {list(UP_AXES)}, got {up!r}")
    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"mesh file {path} does not exist")
    try:  # unprocessed, so the non-finite vertices are still there to count
        loaded = trimesh.load(str(path), process=False)
        parts = loaded.dump(concatenate=False) if isinstance(loaded, trimesh.Scene) else [loaded]
    except Exception as exc:  # trimesh's loaders raise many types for a damaged file
        raise MeshFileError(f"{path} is not a mesh file trimesh can read ({type(exc).__name__}: {exc})") from None
    parts = [m for m in parts if isinstance(m, trimesh.Trimesh) and len(m.faces)]
    if not parts:
        raise MeshFileError(f"{path} holds no triangle mesh")
    offsets = np.cumsum([0] + [len(m.vertices) for m in parts[:-1]])
    vertices = np.concatenate([np.asarray(m.vertices, np.float64) for m in parts])
    faces = np.concatenate([np.asarray(m.faces, np.int64) + o for m, o in zip(parts, offsets)])
    first = {}  # a material's label: the first part that has it (a part without one: its own)
    labels = [first.setdefault(_material_name(m, i), len(first)) for i, m in enumerate(parts)]
    material = np.repeat(np.array(labels, dtype=np.int64), [len(m.faces) for m in parts])
    colors = _corner_colors(parts)
    keep = _finite_faces(path, vertices, faces)
    faces, material = faces[keep], material[keep]
    if len(faces) == 0:
        raise MeshFileError(f"{path}: no face has only finite vertices")
    vertices = np.where(np.isfinite(vertices), vertices, 0.0)  # unused now: processing drops them
    if up == "Y":
        vertices = vertices @ _Y_UP_TO_Z_UP.T
    # One textured part keeps its texture (its UVs are per vertex, whose count is kept; merging
    # keeps vertices of different UVs apart), for the guidance to sample.
    textured = len(parts) == 1 and getattr(parts[0].visual, "kind", None) == "texture"
    mesh = trimesh.Trimesh(vertices, faces, visual=parts[0].visual if textured else None,
                           process=True)  # merges vertices; faces keep their order
    if len(first) > 1 and len(np.unique(material)) > 1:
        mesh.face_attributes["material"] = material
    if colors is not None:
        mesh.face_attributes["colors"] = colors[keep]
    return mesh


def _corner_colors(parts: list) -> np.ndarray | None:
    """(F, 3, 3) RGB in [0, 1] at each face corner when every part has vertex colours, None
    otherwise (merging vertices would blend a colour attribute; a face keeps its corners')."""
    if not all(getattr(m.visual, "kind", None) == "vertex" for m in parts):
        return None
    return np.concatenate([np.asarray(m.visual.vertex_colors, np.float64)[:, :3][m.faces] / 255.0 for m in parts])


def _material_name(part: trimesh.Trimesh, index: int):
    material = getattr(part.visual, "material", None)
    name = getattr(material, "name", None)
    return name if name else ("part", index)


def _finite_faces(path: Path, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bools: the faces whose vertices are all finite; warns naming the count of the others."""
    bad = ~np.isfinite(vertices).all(1)
    keep = ~bad[faces].any(1)
    if bad.any():
        warnings.warn(f"{path}: {int(bad.sum())} of {len(vertices)} vertices are NaN or Inf; dropped them "
                      f"and the {int((~keep).sum())} faces that use them", MeshFileWarning, stacklevel=3)
    return keep
