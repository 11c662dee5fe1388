"""A fourth guidance source, added as the README says: one core class registered with
``core.guidance.registry`` and one ``scene.sources`` entry. Everything else (the settings,
the panel, the Generate operator, the result store) offers it, checks it, reads it, builds
it and records it without a change of its own."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
import pytest
import torch

from core.camera import Camera
from core.guidance.base import Guidance, fit_unit_sphere
from core.guidance.registry import configure
from dream3dvg_testing import ROOT, ProxyPanel, RecordingLayout, addon_module

TINY = {"n_paths": 4, "steps": 3, "resolution": 32, "seed": 0, "style": "sketch", "contour_layer": False}


# -- the one core file: a point cloud drawn as its points -----------------------------------

@dataclass
class CloudConfig:
    style: str = "sketch"
    dot_px: int = 1  # half-width of a point's dot in the targets


class CloudGuidance(Guidance):
    """Targets: each point as a black dot; depth: the nearest point per pixel."""

    Config = CloudConfig

    def __init__(self, points: np.ndarray, config: CloudConfig | None = None, **settings):
        self.config = configure(CloudConfig, config, settings)
        self.style = self.config.style
        centre, scale = fit_unit_sphere(points)
        self.points = (np.asarray(points, dtype=np.float64) - centre) / scale
        self.transform = np.diag([scale, scale, scale, 1.0])
        self.transform[:3, 3] = centre

    @classmethod
    def from_inputs(cls, inputs: dict, style: str, device: str = "cpu", progress=None) -> "CloudGuidance":
        return cls(inputs["points"], style=style)

    def _dots(self, camera: Camera):
        xy, depth = camera.project(self.points)
        col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
        keep = (depth > 0) & (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
        return row[keep], col[keep], depth[keep]

    def targets(self, cameras, progress):
        out = torch.ones(len(cameras), 3, cameras[0].height, cameras[0].width)
        r = self.config.dot_px
        for i, camera in enumerate(cameras):
            for row, col, _ in zip(*self._dots(camera)):
                out[i, :, max(row - r, 0):row + r + 1, max(col - r, 0):col + r + 1] = 0.0
        return out

    def depth(self, camera):
        depth, alpha = np.zeros((camera.height, camera.width)), np.zeros((camera.height, camera.width))
        row, col, z = self._dots(camera)
        order = np.argsort(-z)  # the nearest point written last wins
        depth[row[order], col[order]], alpha[row[order], col[order]] = z[order], 1.0
        return torch.as_tensor(depth, dtype=torch.float32), torch.as_tensor(alpha, dtype=torch.float32)

    def initial_points(self, n, generator):
        idx = torch.randint(len(self.points), (n,), generator=generator).numpy()
        return self.points[idx]


# -- the one scene entry ---------------------------------------------------------------------

def cloud_entry(sources):
    def problem(context, settings):
        obj = settings.cloud_object
        return None if obj is not None and len(obj.data.vertices) >= 4 else "Pick a point cloud"

    def read(context, settings):
        obj = settings.cloud_object
        m = np.array(obj.matrix_world)
        local = np.array([v.co[:] for v in obj.data.vertices])
        return obj.name, {"points": local @ m[:3, :3].T + m[:3, 3]}

    return sources.Source(
        key="CLOUD", guidance="toy_cloud", label="Cloud", icon="POINTCLOUD_DATA",
        description="Draw a cloud of points (a mesh's vertices)", problem=problem, read=read,
        properties={"cloud_object": bpy.props.PointerProperty(name="Cloud", type=bpy.types.Object)},
        chosen=lambda settings: settings.cloud_object)


@pytest.fixture
def with_cloud(addon):
    """The add-on as it loads with the cloud source in both registries."""
    registry, sources = addon_module(addon, "core.guidance.registry"), addon_module(addon, "scene.sources")
    registry.register("toy_cloud")(CloudGuidance)
    sources.register(cloud_entry(sources))
    addon.unregister()
    addon.register()
    yield addon
    addon.unregister()
    sources.unregister("CLOUD")
    registry.unregister("toy_cloud")
    addon.register()


def _draw(addon):
    main = addon_module(addon, "panels.main")
    layout = RecordingLayout()
    context = type("Context", (), {"scene": bpy.context.scene, "active_object": None,
                                   "preferences": bpy.context.preferences})()
    main.VIEW3D_PT_dream3dvg.draw(ProxyPanel(layout), context)
    return layout


def _cloud_object() -> bpy.types.Object:
    rng = np.random.default_rng(0)
    me = bpy.data.meshes.new("cloud")
    me.from_pydata((rng.normal(size=(200, 3)) * [1.0, 0.5, 0.3] + [2.0, 0.0, 1.0]).tolist(), [], [])
    obj = bpy.data.objects.new("cloud", me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def test_a_registered_source_is_offered_checked_built_and_recorded(with_cloud):
    settings = bpy.context.scene.dream3dvg
    items = addon_module(with_cloud, "scene.sources").enum_items()  # what the Guidance choice offers
    assert [key for key, *_ in items] == ["MESH", "SPLAT", "TEXT", "CLOUD"]
    settings.source = "CLOUD"
    assert settings.source == "CLOUD"
    for key, value in TINY.items():
        setattr(settings, key, value)

    layout = _draw(with_cloud)  # the panel shows the entry's setting and its message
    assert "cloud_object" in layout.props and "mesh_object" not in layout.props
    assert "Pick a point cloud" in " ".join(layout.labels)
    assert ("dream3dvg.generate", False) in layout.operators
    with pytest.raises(RuntimeError, match="Pick a point cloud"):  # the operator, the same message
        bpy.ops.dream3dvg.generate()

    cloud = settings.cloud_object = _cloud_object()
    assert ("dream3dvg.generate", True) in _draw(with_cloud).operators
    assert bpy.ops.dream3dvg.generate() == {"FINISHED"}
    result = bpy.data.objects["cloud sketch"]
    assert result.dream3dvg.is_result and len(result.data.splines) > 0
    # Placed by the core source's own normalisation, the occluder is the entry's object.
    world = np.array([v.co[:] for v in cloud.data.vertices])
    centre, scale = fit_unit_sphere(world)
    np.testing.assert_allclose(np.array(result.matrix_world)[:3, 3], centre, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(np.array(result.matrix_world)[:3, 0]), scale, rtol=1e-5)
    assert result.dream3dvg.occluder == cloud
    config = addon_module(with_cloud, "core.training.trainer").GenerateConfig.from_dict(
        json.loads(result.dream3dvg.config_data)["config"])
    assert (config.n_paths, config.schedule.steps, config.schedule.resolution) == (4, 3, 32)


def test_the_mesh_source_hands_its_materials_to_the_guidance(addon):
    """A two-material mesh reaches the mesh guidance with its triangles' materials, whose
    border the sketch then draws; a one-material mesh brings none."""
    sources = addon_module(addon, "scene.sources")
    registry = addon_module(addon, "core.guidance.registry")
    bpy.ops.mesh.primitive_uv_sphere_add(segments=32, ring_count=16)
    obj = bpy.context.active_object
    for name in ("skin", "paint"):
        material = bpy.data.materials.new(name)
        material.use_nodes = True
        obj.data.materials.append(material)
    settings = bpy.context.scene.dream3dvg
    settings.source, settings.mesh_object = "MESH", obj
    _, _, inputs = sources.read_source(bpy.context, settings)
    assert "groups" not in inputs
    for polygon in obj.data.polygons:  # a painted cap: the polygons above z = 0.5
        polygon.material_index = int(polygon.center.z > 0.5)
    assert registry.build("mesh", inputs, style="sketch").crease_angle == pytest.approx(40.0)  # Line Art's 140
    settings.mesh_crease_angle = math.radians(20.0)  # facets over 20 degrees become creases
    assert registry.build("mesh", sources.read_source(bpy.context, settings)[2], style="sketch").crease_angle \
        == pytest.approx(20.0)
    settings.mesh_crease_angle = math.radians(40.0)
    settings.mesh_material_borders = False  # the panel's switch: no borders asked for
    assert "groups" not in sources.read_source(bpy.context, settings)[2]
    settings.mesh_material_borders = True
    _, _, inputs = sources.read_source(bpy.context, settings)
    guidance = registry.build("mesh", inputs, style="sketch")
    corners = inputs["vertices"][inputs["faces"]]  # (F, 3 corners, xyz), world space
    painted = corners[:, :, 2].mean(1) > 0.5
    assert len(set(guidance.face_groups[painted])) == len(set(guidance.face_groups[~painted])) == 1
    assert guidance.face_groups[painted][0] != guidance.face_groups[~painted][0]
    # The border is the only line of the sketch's targets (a sphere has no ridge): the cap's
    # rim, the ring of its lowest vertices.
    ring = np.concatenate(guidance.ridges) @ guidance.transform[:3, :3].T + guidance.transform[:3, 3]
    np.testing.assert_allclose(ring[:, 2], corners[painted, :, 2].min(), atol=0.01)
    # An icon fills with the materials' colours (sRGB of their Base Color), not a default blue.
    obj.data.materials[1].diffuse_color = (0.0, 0.0, 0.0, 1.0)  # the viewport colour: not what the node shows
    obj.data.materials[1].node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (1, 0, 0, 1)
    settings.style = "icon"
    icon = registry.build("mesh", sources.read_source(bpy.context, settings)[2], style="icon")
    np.testing.assert_allclose(np.unique(icon._face_color[painted], axis=0), [[1.0, 0.0, 0.0]], atol=1e-6)
    settings.style = "sketch"


def test_the_panel_operator_settings_and_store_switch_on_no_source():
    """No string switch on a source key is left where the sources are looked up."""
    for rel in ("panels/main.py", "panels/settings.py", "operators/generate.py", "scene/store.py"):
        text = (Path(ROOT) / rel).read_text(encoding="utf-8")
        assert not [key for key in ('"MESH"', '"SPLAT"', '"TEXT"') if key in text], rel
