"""Views built in threads (``core.parallel_views``): the same buffers as one at a time, and
the torch thread count of the caller kept."""
import threading

import numpy as np
import pytest
import torch
import trimesh

from core.camera import orbit_camera
from core.gaussians import from_mesh
from core.guidance import SplatGuidance
from core.parallel_views import map_views


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_map_views_keeps_order_uses_threads_and_restores_the_thread_count(two_threads):
    workers, inner = set(), []
    both = threading.Barrier(2, timeout=30)  # the first two items meet: two threads, not one fast one

    def square(x):
        if x < 2:
            both.wait()
        workers.add(threading.get_ident())
        inner.append(torch.get_num_threads())
        return x * x

    assert map_views(square, range(12)) == [x * x for x in range(12)]
    assert threading.get_ident() not in workers and len(workers) == 2
    assert set(inner) == {1} and torch.get_num_threads() == 2


def test_map_views_raises_the_error_and_runs_nested_calls_serially(two_threads):
    def fails(x):
        if x == 3:
            raise ValueError("view 3")
        return x

    with pytest.raises(ValueError, match="view 3"):
        map_views(fails, range(6))
    assert torch.get_num_threads() == 2
    # Inside a call the lock is held: the nested map runs on the calling worker thread.
    outer = map_views(lambda x: (threading.get_ident(), map_views(lambda _: threading.get_ident(), range(3))), range(2))
    assert all(set(ids) == {me} for me, ids in outer)


def test_prefetched_splat_views_equal_views_built_one_at_a_time(two_threads):
    torus = trimesh.creation.torus(1.0, 0.4, major_sections=48, minor_sections=16)
    gaussians = from_mesh(torus, n=3000, generator=torch.Generator().manual_seed(0))
    cameras = [orbit_camera(3.5, 40.0 * i, 50.0 + 15.0 * (i % 3), 0.55, 64, 64) for i in range(5)]
    threaded = SplatGuidance(gaussians, cache_size=8)
    built = []
    build = threaded._views._build
    threaded._views._build = lambda cam: built.append(threading.get_ident()) or build(cam)
    threaded.prefetch(cameras + cameras[:2])  # repeats are built once
    assert len(built) == len(cameras) and len(set(built)) == 2
    prefetched = [threaded.buffers(cam) for cam in cameras]
    assert len(built) == len(cameras)  # held: asking for them builds nothing more
    torch.set_num_threads(1)  # the workers' setting: the same arithmetic, bit for bit
    serial = SplatGuidance(gaussians, cache_size=8)
    for ours, cam in zip(prefetched, cameras):
        theirs = serial.buffers(cam)
        for name in ("depth", "mask", "silhouette", "crease_cos", "alpha"):
            assert np.array_equal(getattr(ours, name), getattr(theirs, name)), name


def test_prefetch_builds_at_most_what_it_is_asked_and_nothing_on_one_thread(two_threads):
    gaussians = from_mesh(trimesh.creation.icosphere(2), n=500, generator=torch.Generator().manual_seed(0))
    cameras = [orbit_camera(3.5, 60.0 * i, 70.0, 0.55, 32, 32) for i in range(6)]
    guidance = SplatGuidance(gaussians, cache_size=8)
    guidance.prefetch(cameras, most=2)
    assert len(guidance._views._items) == 2
    guidance.prefetch(cameras, most=3)  # the held ones do not count
    assert len(guidance._views._items) == 5
    torch.set_num_threads(1)
    lazy = SplatGuidance(gaussians, cache_size=8)
    lazy.prefetch(cameras)
    assert len(lazy._views._items) == 0
