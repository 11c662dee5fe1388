"""How well visibility works with splat guidance, by how fuzzy the splat is: one JSON line.

Splats made from Blender's Suzanne (10k Gaussians, ``core.gaussians.from_mesh``) from
flat discs (the default, like a well-trained capture) to round ones, round ones of mixed
opacities, and round, larger, half-transparent, jittered blobs (like a loose capture). 100 strokes on the surface floating up to 2% of the
size (the scenes of tests/core/visibility_scenes.py). Verdicts from what the product uses
(``SplatGuidance.depth``: the front-layer depth and alpha; the Blender driver's ray proxy
``RayOccluder.from_gaussians``) are scored against exact ray casting of the mesh over the
16 test views at 256 px: mean per-sample / per-curve agreement, default and antipodal
rules. Takes ~5 minutes on 2 cores.
"""
import json
import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests", "core"))  # the test scenes

import numpy as np  # noqa: E402
import torch  # noqa: E402

from core.camera import test_views  # noqa: E402
from core.gaussians import from_mesh  # noqa: E402
from core.guidance.raycast import caster_for, point_visibility  # noqa: E402
from core.guidance.splat import SplatGuidance  # noqa: E402
from core.training.metrics import visibility_agreement  # noqa: E402
from core.visibility import RayOccluder, VisibilityEvaluator  # noqa: E402
from visibility_scenes import surface_strokes, suzanne  # noqa: E402

K = 32
# name: (flatness, cover, opacity or a (low, high) uniform range, jitter as a fraction of
# the object radius)
SPLATS = {"flat discs": (0.05, 0.7, 0.95, 0.0), "round": (1.0, 0.7, 0.95, 0.0),
          "round, opacities U(0.05, 0.99)": (1.0, 0.7, (0.05, 0.99), 0.0),
          "round, larger, opacity 0.6, jittered 1%": (1.0, 1.0, 0.6, 0.01)}


def agreement(art, caster, views, **source) -> list[float]:
    ev = VisibilityEvaluator(art, k=K, **source)
    sample, curve = [], []
    for cam in views:
        truth = point_visibility(caster, ev.samples, cam.eye).reshape(art.n_paths, K)
        a = visibility_agreement(ev(cam), truth)
        sample.append(a["sample"])
        curve.append(a["curve"])
    return [round(float(np.mean(sample)), 3), round(float(np.mean(curve)), 3)]


def main():
    torch.set_num_threads(2)
    mesh0 = suzanne(tempfile.mkdtemp())
    views = test_views(256, 256)
    out = {"bench": "splat_visibility", "gaussians": 10000, "strokes": 100, "views": len(views),
           "columns": "[sample, curve] agreement with exact ray casting", "cases": {}}
    for name, (flatness, cover, opacity, jitter) in SPLATS.items():
        g = from_mesh(mesh0, n=10000, generator=torch.Generator().manual_seed(0), flatness=flatness,
                      cover=cover, opacity=opacity if isinstance(opacity, float) else 0.5)
        if not isinstance(opacity, float):
            o = torch.empty(g.n).uniform_(*opacity, generator=torch.Generator().manual_seed(2))
            g.opacity_logits.data = torch.log(o / (1 - o))
        if jitter:
            g.means.data += jitter * torch.randn(g.means.shape, generator=torch.Generator().manual_seed(1))
        guidance = SplatGuidance(g)
        # Score in the guidance's normalised frame, where the strokes live.
        mesh = mesh0.copy()
        mesh.apply_transform(np.linalg.inv(guidance.transform))
        caster = caster_for(mesh)
        art = surface_strokes(mesh, 100, np.random.default_rng(21), float_max=0.04)
        cache = {}

        def depth(cam):
            key = (cam.c2w.tobytes(), cam.width)
            if key not in cache:
                cache[key] = tuple(t.double().numpy() for t in guidance.depth(cam))
            return cache[key]

        case = {"default": agreement(art, caster, views, depth_fn=depth),
                "antipodal": agreement(art, caster, views, depth_fn=depth, rule="antipodal")}
        try:
            case["ray_proxy"] = agreement(art, caster, views,
                                          occluder=RayOccluder.from_gaussians(guidance.gaussians))
        except ValueError as exc:  # no Gaussian opaque enough for a proxy
            case["ray_proxy"] = str(exc)
        out["cases"][name] = case
    print(json.dumps(out))


if __name__ == "__main__":
    main()
