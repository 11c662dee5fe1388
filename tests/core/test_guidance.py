"""Mesh/splat guidance, ray casting and line drawings against closed-form oracles.

Oracles: ray-sphere and ray-box (slab) intersections written here from the camera's own
intrinsics and view matrix, the convex-polyhedron visibility rule, projected outlines of a
cube (convex hull of its 8 projected corners) and its front-facing edges.
"""
import math

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage
from scipy.spatial import ConvexHull

from core.camera import Camera, orbit_camera
from core.camera import test_views as views16
from core.guidance import (CoarseToFine, MeshGuidance, SplatGuidance, point_visibility, raycast,
                           reference_lines)
from core.guidance.lines import ink, luminance_lines

# ---------------------------------------------------------------- analytic oracles


def pixel_rays(cam: Camera):
    """World unit ray directions (H, W, 3) through pixel centres, from K^-1 and the view."""
    j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    pix = np.stack([j, i, np.ones_like(j)], -1)
    d_cam = pix @ np.linalg.inv(cam.intrinsics()).T
    vm = cam.view_matrix_cv()
    d = d_cam @ vm[:3, :3]  # R^T d for row vectors
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def camera_depth(cam: Camera, points):
    return (points - cam.eye) @ cam.forward


def sphere_hits(cam: Camera, centre, radius):
    """(hit mask, depth, cosine between ray and normal) of the analytic sphere."""
    d = pixel_rays(cam)
    oc = cam.eye - np.asarray(centre)
    b = d @ oc
    disc = b * b - (oc @ oc - radius * radius)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    p = cam.eye + t[..., None] * d
    cos = np.abs(np.einsum("...k,...k", (p - centre) / radius, d))
    return hit, np.where(hit, camera_depth(cam, p), 0.0), np.where(hit, cos, 0.0), np.sqrt(
        np.maximum(oc @ oc - b * b, 0.0))


def box_hits(cam: Camera, lo, hi):
    """(hit mask, depth, slab margin) of an axis-aligned box by the slab method."""
    d = pixel_rays(cam)
    with np.errstate(divide="ignore"):
        inv = 1.0 / d
    t0 = (np.asarray(lo) - cam.eye) * inv
    t1 = (np.asarray(hi) - cam.eye) * inv
    t_near = np.minimum(t0, t1).max(-1)
    t_far = np.maximum(t0, t1).min(-1)
    hit = t_far > t_near
    p = cam.eye + t_near[..., None] * d
    return hit, np.where(hit, camera_depth(cam, p), 0.0), np.abs(t_far - t_near)


def some_cameras(width=64, height=48):
    views = views16(width, height)
    return [views[0], views[5], views[11], orbit_camera(3.0, 200.0, 20.0, 0.5, width, height)]


ROTATION = trimesh.transformations.euler_matrix(0.3, 0.5, 0.7)


def rotated_cube(size=1.2):
    cube = trimesh.creation.box((size, size, size))
    cube.apply_transform(ROTATION)
    return cube


def cube_edges(mesh):
    """Unique edges (E, 2) of the cube's 12 sides and the two face normals of each."""
    sides = {}
    for f, tri in enumerate(mesh.faces):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            key = tuple(sorted((tri[a], tri[b])))
            sides.setdefault(key, set()).add(f)
    edges, normals = [], []
    for key, faces in sides.items():
        n = mesh.face_normals[sorted(faces)]
        if len(n) == 2 and n[0] @ n[1] < 0.5:  # a real crease, not a quad's diagonal
            edges.append(key)
            normals.append(n)
    return np.array(edges), np.array(normals)


def points_along(a, b, n=40, margin=0.1):
    u = np.linspace(margin, 1.0 - margin, n)[:, None]
    return a + u * (b - a)


def inside(xy: np.ndarray, width: int, height: int, margin: float = 1.0) -> np.ndarray:
    """The positions (x, y) at least ``margin`` px inside the image."""
    ok = (xy[:, 0] >= margin) & (xy[:, 0] <= width - margin)
    return xy[ok & (xy[:, 1] >= margin) & (xy[:, 1] <= height - margin)]


def ink_near(image_ink: np.ndarray, xy: np.ndarray, radius: float = 1.5) -> np.ndarray:
    """For each pixel position (x, y), is there ink >= 0.5 within ``radius`` px?

    A 1-px line sits on the pixels whose centres are on the object's side of the true
    outline, up to sqrt(1 + 0.5^2) ~ 1.12 px from a point of it.
    """
    ys, xs = np.nonzero(image_ink >= 0.5)
    if len(xs) == 0:
        return np.zeros(len(xy), dtype=bool)
    centres = np.stack([xs + 0.5, ys + 0.5], 1)
    dist = np.linalg.norm(xy[:, None, :] - centres[None], axis=-1).min(1)
    return dist <= radius


def distance_to_polygon(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance of points (N, 2) to the closed polygon's edges."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    u = np.clip(np.einsum("nek,ek->ne", xy[:, None] - a[None], ab) / (ab * ab).sum(1), 0, 1)
    closest = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(xy[:, None] - closest, axis=-1).min(1)


def spectral_high_fraction(img: np.ndarray, cutoff: float = 0.15) -> float:
    """Share of the (mean-removed) image's spectral energy above ``cutoff`` cycles/px."""
    f = np.abs(np.fft.fft2(img - img.mean())) ** 2
    fy = np.fft.fftfreq(img.shape[0])[:, None]
    fx = np.fft.fftfreq(img.shape[1])[None, :]
    high = np.hypot(fx, fy) > cutoff
    return float(f[high].sum() / f.sum())


# ---------------------------------------------------------------- ray casting


def test_raycast_box_depth_and_normals_equal_slab_intersection():
    lo, hi = np.array([-0.7, -0.4, -0.3]), np.array([0.5, 0.6, 0.45])
    box = trimesh.creation.box(bounds=[lo, hi])
    for cam in some_cameras():
        hits = raycast(box, cam)
        ref_hit, ref_depth, margin = box_hits(cam, lo, hi)
        clear = margin > 1e-6  # rays grazing an edge may go either way
        assert np.array_equal(hits.mask[clear], ref_hit[clear])
        both = hits.mask & ref_hit
        assert np.abs(hits.depth[both] - ref_depth[both]).max() < 1e-9
        assert np.all(hits.depth[~hits.mask] == 0) and np.all(hits.face[~hits.mask] == -1)
        # Normals: unit, axis-aligned, pointing towards the eye side of the hit plane.
        n = hits.normal[hits.mask]
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
        assert np.allclose(np.abs(n).max(1), 1.0)
        assert np.all(np.einsum("ik,ik->i", n, cam.eye - hits.points[hits.mask]) > 0)


def test_occlusion_query_matches_slab_entry_distance():
    """MeshCaster.occluded (embree's any-hit query up to dist - margin) against the slab
    method: the segment eye -> point is blocked iff the box's entry distance is below the
    point's distance minus the margin."""
    from core.guidance.raycast import MeshCaster

    lo, hi = np.array([-0.7, -0.4, -0.3]), np.array([0.5, 0.6, 0.45])
    caster = MeshCaster(trimesh.creation.box(bounds=[lo, hi]))
    rng = np.random.default_rng(5)
    eye = np.array([0.4, -3.0, 0.9])
    points = rng.uniform(-1.2, 1.2, (4000, 3))
    offset = points - eye
    dist = np.linalg.norm(offset, axis=1)
    d = offset / dist[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - eye) / d, (hi - eye) / d
    enter = np.minimum(t0, t1).max(1)
    leave = np.maximum(t0, t1).min(1)
    hits_box = enter <= leave
    for margin in (0.0, 0.05, 0.3):
        truth = hits_box & (enter < dist - margin)
        clear = np.abs(enter - (dist - margin)) > 1e-5  # points on the entry face either way
        got = caster.occluded(eye, points, margin)
        assert 0.1 < truth.mean() < 0.9
        assert np.array_equal(got[clear], truth[clear])


def test_raycast_sphere_depth_matches_analytic_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=5)
    # The tessellation lies between the inscribed radius of its faces and 1.
    inner = float(np.min(np.einsum("ij,ij->i", sphere.face_normals, sphere.triangles[:, 0])))
    dev = 1.0 - inner
    for cam in some_cameras(80, 60):
        hits = raycast(sphere, cam)
        ref_hit, ref_depth, cos, impact = sphere_hits(cam, np.zeros(3), 1.0)
        assert np.all(hits.mask[impact < inner - 1e-9]) and not np.any(hits.mask[impact > 1.0])
        steep = ref_hit & hits.mask & (cos > 0.3)
        assert steep.sum() > 100
        assert np.abs(hits.depth[steep] - ref_depth[steep]).max() <= dev / 0.3 + 1e-9
        # Hit points lie on the mesh: between the inscribed radius and the unit sphere.
        r = np.linalg.norm(hits.points[hits.mask], axis=1)
        assert r.min() >= inner - 1e-9 and r.max() <= 1.0 + 1e-9


def test_raycast_hits_project_to_their_pixel_centres():
    mesh = trimesh.creation.torus(0.7, 0.3)
    cam = orbit_camera(3.5, 30.0, 60.0, 0.55, 40, 30)
    hits = raycast(mesh, cam)
    xy, depth = cam.project(hits.points[hits.mask])
    rows, cols = np.nonzero(hits.mask)
    assert np.abs(xy - np.stack([cols + 0.5, rows + 0.5], 1)).max() < 1e-6
    assert np.abs(depth - hits.depth[hits.mask]).max() < 1e-9
    # Smoothed normals stay unit and close to the face normals of a fine mesh.
    smooth = raycast(mesh, cam, smooth_angle=60.0)
    ns = smooth.normal[smooth.mask]
    assert np.allclose(np.linalg.norm(ns, axis=1), 1.0)
    assert np.einsum("ik,ik->i", ns, hits.normal[hits.mask]).min() > math.cos(math.radians(20))


@pytest.mark.parametrize("bad", ["empty", "nofaces", "nan"])
def test_bad_meshes_raise_value_error(bad):
    cam = orbit_camera(3.5, 0.0, 90.0, 0.55, 8, 8)
    if bad == "empty":
        mesh = trimesh.Trimesh()
    elif bad == "nofaces":
        mesh = trimesh.Trimesh(vertices=np.random.default_rng(0).normal(size=(5, 3)),
                               faces=np.zeros((0, 3), int))
    else:
        mesh = trimesh.creation.box()
        mesh.vertices[0, 0] = np.nan
    with pytest.raises(ValueError):
        raycast(mesh, cam)
    with pytest.raises(ValueError):
        MeshGuidance(mesh)
    with pytest.raises(ValueError):
        point_visibility(mesh, np.zeros((2, 3)), np.array([3.0, 0, 0]))


# ---------------------------------------------------------------- point visibility


def test_point_visibility_on_sphere_matches_front_facing_rule():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    points, _ = trimesh.sample.sample_surface(sphere, 20000, seed=1)
    agree, total = 0, 0
    for cam in views16()[::3]:
        visible = point_visibility(sphere, points, cam.eye)
        normal = points / np.linalg.norm(points, axis=1, keepdims=True)
        to_eye = cam.eye - points
        cos = np.einsum("ik,ik->i", normal, to_eye / np.linalg.norm(to_eye, axis=1, keepdims=True))
        away = np.abs(cos) > 0.02  # away from the exact terminator
        agree += int(np.sum(visible[away] == (cos[away] > 0)))
        total += int(away.sum())
    assert agree / total >= 0.995


def test_point_visibility_inside_outside_and_validation():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    eye = np.array([0.0, -3.5, 0.5])
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    inside = 0.5 * dirs  # any ray from outside to them crosses the surface first
    assert not point_visibility(sphere, inside, eye).any()
    # Points between the eye and the sphere's near side, and far off to the side.
    near = eye + rng.uniform(0.1, 1.5, (200, 1)) * (-eye / np.linalg.norm(eye))
    side = np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 3.0]])
    assert point_visibility(sphere, np.vstack([near, side, eye[None]]), eye).all()
    # Just beneath the surface within the tolerance: still visible; far beneath: hidden.
    front = -eye / np.linalg.norm(eye)
    p_surface = -front * 1.0  # the point of the sphere nearest the eye (approx.)
    assert point_visibility(sphere, (p_surface * 0.99)[None], eye, eps=0.05).all()
    with pytest.raises(ValueError):
        point_visibility(sphere, np.full((2, 3), np.nan), eye)
    with pytest.raises(ValueError):
        point_visibility(sphere, np.zeros((2, 2)), eye)


# ---------------------------------------------------------------- line drawings


def test_reference_lines_of_a_cube_follow_its_projected_outline():
    cube = trimesh.creation.box((1.2, 1.2, 1.2))
    for cam in views16(96, 96):
        lines = reference_lines(cube, cam)
        xy, _ = cam.project(cube.vertices)
        hull = xy[ConvexHull(xy).vertices]
        on = inside(np.vstack([points_along(hull[k], hull[(k + 1) % len(hull)], 20)
                               for k in range(len(hull))]), 96, 96)
        assert len(on) > 40 and ink_near(lines.astype(float), on, 1.2).all()
        # No ink far from every projected edge of the cube.
        edges, _ = cube_edges(cube)
        samples = np.vstack([points_along(xy[a], xy[b], 60, 0.0) for a, b in edges])
        ys, xs = np.nonzero(lines)
        centres = np.stack([xs + 0.5, ys + 0.5], 1)
        gap = np.linalg.norm(centres[:, None] - samples[None], axis=-1).min(1)
        assert gap.max() < 2.0


def test_cube_targets_hold_silhouettes_and_visible_creases_in_all_test_views():
    cube = rotated_cube()
    guidance = MeshGuidance(cube, crease_angle=30.0)
    views = views16(96, 96)
    targets = guidance.targets(views, 1.0)
    coarse = guidance.targets(views, 0.0)
    verts = guidance.mesh.vertices
    edges, normals = cube_edges(guidance.mesh)
    checked = 0
    for k, cam in enumerate(views):
        fine_ink = 1.0 - targets[k, 0].numpy()
        coarse_ink = 1.0 - coarse[k, 0].numpy()
        xy, _ = cam.project(verts)
        hull = xy[ConvexHull(xy).vertices]
        outline = inside(np.vstack([points_along(hull[i], hull[(i + 1) % len(hull)], 15)
                                    for i in range(len(hull))]), 96, 96)
        assert ink_near(fine_ink, outline).all(), f"silhouette missing in view {k}"
        assert ink_near(coarse_ink, outline).all(), f"coarse silhouette missing in view {k}"
        # Creases: edges whose two faces both face the eye (convex cube: all visible).
        mid = verts[edges].mean(1)
        facing = np.einsum("ejk,ek->ej", normals, cam.eye - mid) > 0.05
        creases = [e for e, f in zip(edges, facing) if f.all()]
        checked += len(creases)
        for a, b in creases:
            along = inside(points_along(xy[a], xy[b], 15, 0.2), 96, 96)
            assert ink_near(fine_ink, along).all(), f"crease missing in view {k}"
            # Coarse targets have silhouettes only: no ink on interior creases' middles.
            middle = inside(points_along(xy[a], xy[b], 5, 0.4), 96, 96)
            middle = middle[distance_to_polygon(middle, hull) > 4.0]
            assert not ink_near(coarse_ink, middle, 0.5).any()
    assert checked >= 16  # a cube in general position shows 1-3 interior edges per view


def test_targets_shape_range_background_and_coarse_to_fine():
    for style in ("sketch", "icon"):
        guidance = MeshGuidance(rotated_cube(), style=style)
        cams = [orbit_camera(3.5, az, 70.0, 0.55, 128, 96) for az in (10.0, 130.0)]
        fine = guidance.targets(cams, 1.0)
        mid = guidance.targets(cams, 0.5)
        coarse = guidance.targets(cams, 0.0)
        for t in (fine, mid, coarse):
            assert t.shape == (2, 3, 96, 128) and t.dtype == torch.float32
            assert float(t.min()) >= 0.0 and float(t.max()) <= 1.0
            assert torch.all(t[:, :, :3, :3] >= 0.999)  # white page
        for k in range(2):
            _, alpha = guidance.depth(cams[k])
            far = ~torch.from_numpy(
                ndimage.binary_dilation(alpha.numpy() > 0, iterations=4))
            assert torch.all(fine[k][:, far] >= 0.999)
            f = spectral_high_fraction(fine[k].mean(0).numpy())
            m = spectral_high_fraction(mid[k].mean(0).numpy())
            c = spectral_high_fraction(coarse[k].mean(0).numpy())
            assert c < m < f, (style, c, m, f)
    with pytest.raises(ValueError):
        guidance.targets(cams, 1.5)
    with pytest.raises(ValueError):
        guidance.targets([cams[0], cams[0].with_size(64, 64)], 0.5)
    with pytest.raises(ValueError):
        guidance.targets([], 0.5)


def test_line_width_follows_the_image_width():
    cube = rotated_cube()
    cam = orbit_camera(3.5, 20.0, 70.0, 0.55, 256, 256)
    sched = CoarseToFine()
    assert sched.line_width(1.0, 512) == pytest.approx(3.0)
    assert sched.line_width(1.0, 256) == pytest.approx(1.5)
    assert sched.line_width(0.0, 512) > sched.line_width(0.5, 512) > sched.line_width(1.0, 512)
    target = MeshGuidance(cube).targets([cam], 1.0)[0, 0].numpy()
    lines = reference_lines(MeshGuidance(cube).mesh, cam)
    # Ink per line pixel ~ the line width (1.5 px at 256 wide).
    assert 1.0 < (1.0 - target).sum() / lines.sum() < 2.2


def test_ink_and_luminance_edges():
    lines = np.zeros((40, 40), dtype=bool)
    lines[20, 5:35] = True
    for width in (1.0, 3.0, 6.0):
        profile = ink(lines, width)[:, 20]
        assert profile.sum() == pytest.approx(width, abs=0.5 if width > 1 else 0.1)
    blurred = ink(lines, 3.0, sigma=2.0)
    assert blurred.max() == pytest.approx(1.0, abs=0.05) and blurred[:, 20].sum() > 3.0
    img = np.ones((3, 32, 32))
    img[:, :, 16:] = 0.2
    edges = luminance_lines(img)
    cols = np.nonzero(edges.any(0))[0]
    assert set(cols) <= {15, 16} and edges[:, 15:17].any(1)[2:-2].all()
    assert not luminance_lines(np.ones((3, 16, 16))).any()


# ---------------------------------------------------------------- mesh guidance


def test_mesh_guidance_normalises_and_gives_exact_depth():
    box = trimesh.creation.box((4.0, 2.0, 1.0))
    box.apply_translation((10.0, -3.0, 2.0))
    g = MeshGuidance(box)
    r = np.linalg.norm(g.mesh.vertices, axis=1)
    assert r.max() == pytest.approx(1.0) and np.allclose(g.mesh.bounds.mean(0), 0.0)
    back = g.mesh.vertices @ g.transform[:3, :3].T + g.transform[:3, 3]
    assert np.allclose(back, box.vertices)
    cam = orbit_camera(3.5, 40.0, 70.0, 0.55, 48, 40)
    depth, alpha = g.depth(cam)
    assert depth.dtype == torch.float32 and depth.shape == (40, 48)
    lo, hi = g.mesh.bounds
    ref_hit, ref_depth, margin = box_hits(cam, lo, hi)
    clear = margin > 1e-6
    assert np.array_equal(alpha.numpy()[clear] > 0, ref_hit[clear])
    both = (alpha.numpy() > 0) & ref_hit
    assert np.abs(depth.numpy()[both] - ref_depth[both]).max() < 1e-5
    assert torch.all(depth[alpha == 0] == 0)
    pts = g.initial_points(500, torch.Generator().manual_seed(3))
    again = g.initial_points(500, torch.Generator().manual_seed(3))
    assert pts.shape == (500, 3) and np.array_equal(pts, again)
    # On the surface: some coordinate is at the box's half extent.
    assert np.allclose(np.max(np.abs(pts) / hi, axis=1), 1.0)
    with pytest.raises(ValueError):
        g.initial_points(0, torch.Generator())
    with pytest.raises(ValueError):
        MeshGuidance(box, style="oil")


def test_icon_targets_use_mesh_colours_on_white():
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    box.visual.face_colors = np.tile([200, 30, 30, 255], (len(box.faces), 1))
    g = MeshGuidance(box, style="icon")
    cam = orbit_camera(3.0, 30.0, 60.0, 0.55, 64, 64)
    t = g.targets([cam], 1.0)[0].numpy()
    _, alpha = g.depth(cam)
    inner = ndimage.binary_erosion(alpha.numpy() > 0, iterations=2)
    r, gr, b = t[0][inner], t[1][inner], t[2][inner]
    assert np.all(r > 2 * gr) and np.allclose(gr, b, atol=0.02)
    # Flat: a few shade levels only.
    assert len(np.unique(np.round(r, 3))) <= 4
    assert np.all(t[:, ~ndimage.binary_dilation(alpha.numpy() > 0, iterations=2)] == 1.0)


# ---------------------------------------------------------------- splat guidance


def sphere_gaussians(n=2500, radius=0.8, centre=(0.1, -0.2, 0.05)):
    """Flat opaque discs tangent to a sphere (Fibonacci points), built by hand."""
    from core.gaussians import Gaussians, matrix_to_quat
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    normal = np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), np.cos(phi)], 1)
    t1 = np.cross(normal, [0.3, 0.5, 0.8])
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    frames = np.stack([t1, np.cross(normal, t1), normal], 2)
    sigma = radius * math.sqrt(4 * math.pi / n)
    return Gaussians.from_numpy({
        "means": np.asarray(centre) + radius * normal,
        "log_scales": np.log(np.tile([sigma, sigma, 0.05 * sigma], (n, 1))),
        "quats": matrix_to_quat(frames), "opacity_logits": np.full(n, 4.0),
        "sh_dc": np.zeros((n, 3))})


def test_splat_guidance_depth_and_lines_of_a_sphere():
    g = SplatGuidance(sphere_gaussians(), cache_size=4)
    t = g.transform
    centre = (np.array([0.1, -0.2, 0.05]) - t[:3, 3]) / t[0, 0]
    radius = 0.8 / t[0, 0]
    assert radius == pytest.approx(1.0, abs=0.01)
    for cam in (orbit_camera(5.0, 30.0, 70.0, 0.55, 48, 48),
                orbit_camera(5.0, 250.0, 120.0, 0.55, 48, 48)):
        depth, alpha = g.depth(cam)
        hit, ref, cos, _ = sphere_hits(cam, centre, radius)
        solid = (alpha.numpy() > 0.5) & hit
        rel = np.abs(depth.numpy() - ref) / np.maximum(ref, 1e-9)
        # Depth of the means: off-ray discs on a steep surface shift it by ~ sigma tan(angle),
        # so the 1% bound holds where the surface faces the camera (angle < 45 deg).
        facing = solid & (cos > 0.7)
        assert facing.sum() > 300 and rel[facing].max() < 0.01
        assert np.median(rel[solid & (cos > 0.3)]) < 0.01
        sketch = g.targets([cam], 1.0)[0, 0].numpy()
        # The analytic outline circle is inked.
        angle = np.linspace(0, 2 * math.pi, 64, endpoint=False)
        right, up = cam.c2w[:3, 0], cam.c2w[:3, 1]
        dist = np.linalg.norm(cam.eye - centre)
        rim_r = radius * math.sqrt(dist ** 2 - radius ** 2) / dist  # tangent-cone circle
        rim_c = centre + (cam.eye - centre) * (radius ** 2 / dist ** 2)
        rim = rim_c + rim_r * (np.cos(angle)[:, None] * right + np.sin(angle)[:, None] * up)
        xy, _ = cam.project(rim)
        assert len(inside(xy, 48, 48)) == len(xy) and ink_near(1.0 - sketch, xy, 1.5).all()
    pts = g.initial_points(100, torch.Generator().manual_seed(0))
    assert np.allclose(np.linalg.norm(pts - centre, axis=1), radius, atol=1e-5)
    icon = SplatGuidance(sphere_gaussians(400), style="icon").targets(
        [orbit_camera(3.5, 0.0, 90.0, 0.55, 32, 32)], 1.0)
    assert icon.shape == (1, 3, 32, 32) and torch.all(icon[0, :, 0, 0] > 0.99)
    with pytest.raises(ValueError):
        SplatGuidance("not gaussians")


def test_splat_guidance_sketch_of_a_cube_has_outline_and_creases_without_noise():
    from core.gaussians import from_mesh
    cube = rotated_cube()
    g = SplatGuidance(from_mesh(cube, n=4000, generator=torch.Generator().manual_seed(0)))
    to_norm = np.linalg.inv(g.transform)
    verts = cube.vertices @ to_norm[:3, :3].T + to_norm[:3, 3]
    edges, normals = cube_edges(cube)  # a uniform scale keeps the normals
    for cam in (views16(80, 80)[3], views16(80, 80)[12]):
        fine = 1.0 - g.targets([cam], 1.0)[0, 0].numpy()
        xy, _ = cam.project(verts)
        hull = xy[ConvexHull(xy).vertices]
        outline = inside(np.vstack([points_along(hull[i], hull[(i + 1) % len(hull)], 15)
                                    for i in range(len(hull))]), 80, 80)
        # Disc-shaped Gaussians blur the outline by about their size (~1.5 px here).
        assert ink_near(fine, outline, 2.5).mean() >= 0.95
        mid = verts[edges].mean(1)
        facing = np.einsum("ejk,ek->ej", normals, cam.eye - mid) > 0.05
        creases = [inside(points_along(xy[a], xy[b], 15, 0.2), 80, 80)
                   for (a, b), f in zip(edges, facing) if f.all()]
        assert creases and ink_near(fine, np.vstack(creases), 2.5).mean() >= 0.9
        # Noise: almost no ink away from the cube's projected edges.
        samples = np.vstack([points_along(xy[a], xy[b], 60, 0.0) for a, b in edges])
        ys, xs = np.nonzero(fine > 0.5)
        gap = np.linalg.norm(np.stack([xs + 0.5, ys + 0.5], 1)[:, None] - samples[None], axis=-1)
        assert (gap.min(1) > 3.0).mean() < 0.01


def test_splat_surface_sample_normals_point_out_of_a_torus():
    """The splat's surface sample: its Gaussians' centres, with normals that agree with the
    torus's own outward face normals (the mesh they were sampled from) at the nearest face,
    the hole's inner side and the faces no axis view sees head-on included."""
    from core.gaussians import from_mesh
    from core.vector.surface_lift import SurfaceSample

    torus = trimesh.creation.torus(1.0, 0.4, major_sections=64, minor_sections=24)
    splat = SplatGuidance(from_mesh(torus, n=6000, generator=torch.Generator().manual_seed(0)))
    sample = splat.surface_sample()
    assert np.allclose(sample.points, splat.gaussians.means.double().numpy())
    mesh = torus.copy()
    mesh.apply_transform(np.linalg.inv(splat.transform))  # into the splat's normalised space
    _, outward = SurfaceSample.from_mesh(mesh).signed_distance(sample.points)
    assert (np.einsum("ij,ij->i", outward, sample.normals) > 0.5).mean() > 0.98


def test_splat_depth_is_the_front_layer_where_the_far_side_shows_through_gaps():
    # Evenly spaced discs leave holes in the front layer (coverage ~0.9 there): the far side
    # fills them, and the plain render's depth is pulled towards it in blotches.
    from core.gaussians import from_mesh
    cube = rotated_cube()
    g = SplatGuidance(from_mesh(cube, n=4000, generator=torch.Generator().manual_seed(0)))
    edges, _ = cube_edges(cube)
    cube.apply_transform(np.linalg.inv(g.transform))
    for cam in (views16(80, 80)[3], views16(80, 80)[12]):
        hits = raycast(cube, cam)
        # Faces seen well (not edge-on), more than 3 px from every projected edge.
        xy, _ = cam.project(cube.vertices)
        samples = np.vstack([points_along(xy[a], xy[b], 60, 0.0) for a, b in edges])
        ys, xs = np.mgrid[:cam.height, :cam.width] + 0.5
        centres = np.stack([xs.ravel(), ys.ravel()], 1)
        gap = np.linalg.norm(centres[:, None] - samples[None], axis=-1).min(1)
        facing = np.abs(np.einsum("...k,...k", hits.normal, hits.rays)) > 0.3
        inner = hits.mask & facing & (gap.reshape(hits.mask.shape) > 3.0)
        depth = g.depth(cam)[0].numpy()
        plain = g.render(cam)["depth"].numpy()
        rel = np.abs(depth - hits.depth)[inner] / hits.depth[inner]
        rel_plain = np.abs(plain - hits.depth)[inner] / hits.depth[inner]
        assert (rel > 0.01).mean() < 0.01 < (rel_plain > 0.01).mean()


def test_luminance_option_draws_colour_boundaries():
    quad = trimesh.Trimesh(vertices=[[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]],
                           faces=[[0, 1, 2], [0, 2, 3]], process=False)
    quad.visual.face_colors = [[220, 30, 30, 255], [30, 30, 220, 255]]
    cam = orbit_camera(3.5, 0.0, 0.0, 0.55, 64, 64)  # straight down on the square
    g = MeshGuidance(quad, luminance=True)
    diagonal = np.stack([np.linspace(-0.5, 0.5, 9)] * 2 + [np.zeros(9)], 1) / np.sqrt(2)
    xy, _ = cam.project(diagonal)
    assert ink_near(1.0 - g.targets([cam], 1.0)[0, 0].numpy(), xy).all()
    # Two flat colours are paint: their border is a line without the option too (a gradient
    # is no paint: test_features).
    assert ink_near(1.0 - MeshGuidance(quad).targets([cam], 1.0)[0, 0].numpy(), xy).all()


def test_every_large_depth_jump_is_drawn_and_smooth_surfaces_draw_nothing_inside():
    # Coarse meshes fold behind themselves near contour ends: lines must survive there too.
    for sections in (12, 48):
        torus = trimesh.creation.torus(0.7, 0.3, major_sections=sections,
                                       minor_sections=sections // 2)
        for cam in (orbit_camera(3.5, 30.0, 60.0, 0.55, 96, 96),
                    orbit_camera(3.5, 200.0, 75.0, 0.55, 96, 96)):
            hits = raycast(torus, cam)
            lines = reference_lines(torus, cam, crease_angle=179.0)  # silhouettes only
            d = hits.depth
            for a, b in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                         ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
                both = hits.mask[a] & hits.mask[b]
                jump = both & (np.abs(d[a] - d[b]) > 0.1 * np.minimum(d[a], d[b]))
                nearer_a = d[a] <= d[b]
                drawn = np.where(nearer_a, lines[a], lines[b])
                assert drawn[jump].all(), (sections, int(jump.sum()), int((~drawn[jump]).sum()))
    sphere = trimesh.creation.icosphere(subdivisions=4)
    for cam in some_cameras(96, 72):
        hits = raycast(sphere, cam)
        inner = ndimage.binary_erosion(hits.mask, iterations=2)
        assert not reference_lines(sphere, cam)[inner].any()


def first_hit_brute_force(mesh, origin, directions):
    """Nearest ray parameter (N,) over all triangles (Moller-Trumbore, float64), inf if none."""
    tri = mesh.triangles
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(directions[:, None], e2[None])                    # (N, F, 3)
    det = np.einsum("nfk,fk->nf", p, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = origin - tri[:, 0]                                        # (F, 3)
        u = np.einsum("nfk,fk->nf", p, s) * inv
        q = np.cross(s, e1)                                           # (F, 3)
        v = np.einsum("nk,fk->nf", directions, q) * inv
        t = np.einsum("fk,fk->f", e2, q)[None] * inv
    ok = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.where(ok, t, np.inf).min(1)


def test_point_visibility_on_a_torus_matches_brute_force_ray_tests():
    torus = trimesh.creation.torus(0.7, 0.3, major_sections=24, minor_sections=12)
    points, _ = trimesh.sample.sample_surface(torus, 1500, seed=4)
    for cam in (orbit_camera(3.5, 20.0, 60.0), orbit_camera(3.5, 160.0, 85.0)):
        visible = point_visibility(torus, points, cam.eye)
        t = first_hit_brute_force(torus, cam.eye, points - cam.eye)  # t = 1 at the point
        truth = t >= 1.0 - 1e-3
        assert np.mean(visible == truth) >= 0.995
        assert 0.2 < visible.mean() < 0.8
