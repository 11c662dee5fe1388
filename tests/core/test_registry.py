"""core.guidance.registry: sources by name, each with its Config; core.device's one pick."""
import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from core.device import pick_device
from core.guidance import MeshGuidance, SplatGuidance, registry
from core.guidance.text import TextGuidance


def test_the_three_sources_are_registered_with_their_configs():
    assert {"mesh": MeshGuidance, "splat": SplatGuidance, "text": TextGuidance}.items() <= \
        {name: registry.source(name) for name in registry.names()}.items()
    for name in ("mesh", "splat", "text"):
        assert dataclasses.is_dataclass(registry.source(name).Config)


def test_a_mesh_source_is_built_from_plain_arrays():
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    vertices = np.asarray(box.vertices) + [3.0, -1.0, 2.0]
    g = registry.build("mesh", {"vertices": vertices, "faces": np.asarray(box.faces)}, style="icon")
    assert isinstance(g, MeshGuidance) and g.style == "icon" and g.config.style == "icon"
    back = np.asarray(g.mesh.vertices) @ g.transform[:3, :3].T + g.transform[:3, 3]
    np.testing.assert_allclose(back, vertices, atol=1e-9)
    assert np.linalg.norm(g.mesh.vertices, axis=1).max() == pytest.approx(1.0)


def test_keywords_replace_config_fields_and_are_checked():
    box = trimesh.creation.box()
    g = MeshGuidance(box, MeshGuidance.Config(crease_angle=25.0), levels=5)
    assert (g.config.crease_angle, g.config.levels, g.crease_angle) == (25.0, 5, 25.0)
    with pytest.raises(TypeError, match="crease"):
        MeshGuidance(box, creases=3)
    with pytest.raises(ValueError, match="alpha_threshold"):
        SplatGuidance.Config(alpha_threshold=1.5)
    with pytest.raises(ValueError, match="mode"):
        TextGuidance.Config(mode="parallel")


def test_registering_refuses_clashes_and_classes_without_a_config():
    @dataclasses.dataclass
    class Config:
        style: str = "sketch"

    class Toy:
        pass

    with pytest.raises(TypeError, match="Config dataclass"):
        registry.register("toy")(Toy)
    Toy.Config = Config
    registry.register("toy")(Toy)
    try:
        assert registry.source("toy") is Toy and "toy" in registry.names()
        registry.register("toy")(Toy)  # the same class again is no clash
        with pytest.raises(ValueError, match="registered already"):
            registry.register("toy")(type("Other", (), {"Config": Config}))
    finally:
        registry.unregister("toy")
    with pytest.raises(ValueError, match="unknown guidance source 'toy'"):
        registry.source("toy")


def test_pick_device():
    assert pick_device("CPU") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            pick_device("cuda:0")
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            assert pick_device("AUTO") == torch.device("cpu")
    else:
        assert pick_device("auto") == torch.device("cuda")
