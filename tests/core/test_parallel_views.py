"""Views built in threads (``core.parallel_views``): the same buffers as one at a time, and
the torch thread count of the caller kept."""
import threading
import time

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
    _same_as_one_thread(gaussians, prefetched, cameras)


def _same_as_one_thread(gaussians, views, cameras) -> None:
    """``views`` of ``cameras`` equal those built one at a time on one thread (the workers'
    setting: the same arithmetic, bit for bit)."""
    torch.set_num_threads(1)
    serial = SplatGuidance(gaussians, cache_size=8)
    for ours, cam in zip(views, cameras):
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


def _held_behind(guidance, fail: bool = False):
    """``guidance`` whose builds on other threads wait for the returned event to be set
    (and then fail, with ``fail``); the builds are recorded as (thread, azimuth key)."""
    main, release, built = threading.get_ident(), threading.Event(), []
    build = guidance._views._build

    def held(cam):
        if threading.get_ident() != main:
            assert release.wait(30)
            if fail:
                raise RuntimeError("render failed")
        built.append((threading.get_ident(), tuple(cam.eye.round(6))))
        return build(cam)

    guidance._views._build = held
    return release, built


def _first_running(guidance) -> None:
    """Waits until the first view queued behind is being built (held)."""
    first = next(iter(guidance._views._pending.values()))
    for _ in range(3000):
        if first.running():
            return
        time.sleep(0.01)
    raise AssertionError("the builder thread never started")


def test_views_built_behind_are_the_same_built_once_and_waited_for(two_threads):
    gaussians = from_mesh(trimesh.creation.icosphere(2), n=800, generator=torch.Generator().manual_seed(0))
    cameras = [orbit_camera(3.5, 50.0 * i, 65.0, 0.55, 48, 48) for i in range(5)]
    guidance = SplatGuidance(gaussians, cache_size=8)
    release, built = _held_behind(guidance)
    guidance.build_behind(cameras + cameras[:2], most=3)  # repeats queue once; three at most
    guidance.build_behind(cameras, most=3)  # three waiting or being built already: nothing more
    assert len(guidance._views._pending) == 3
    _first_running(guidance)
    # Camera 0 is being built behind (held); camera 2 waits in the queue: asked for now, it
    # is taken out of the queue and built here, at once.
    mine = guidance.buffers(cameras[2])
    assert built == [(threading.get_ident(), tuple(cameras[2].eye.round(6)))]
    release.set()
    behind = [guidance.buffers(cam) for cam in cameras[:2]]  # built behind: waited for, not built again
    assert len(built) == 3 and all(t != threading.get_ident() for t, _ in built[1:])
    assert sorted(key for _, key in built) == sorted(tuple(c.eye.round(6)) for c in cameras[:3])
    _same_as_one_thread(gaussians, behind + [mine], cameras[:3])


def _queue_held(count: int):
    """A splat guidance with ``count`` views queued behind, the first being built (held)."""
    gaussians = from_mesh(trimesh.creation.icosphere(2), n=500, generator=torch.Generator().manual_seed(0))
    cameras = [orbit_camera(3.5, 60.0 * i, 70.0, 0.55, 32, 32) for i in range(count)]
    guidance = SplatGuidance(gaussians, cache_size=8)
    release, built = _held_behind(guidance)
    guidance.build_behind(cameras, most=count)
    _first_running(guidance)
    return guidance, cameras, release, built


def _drain(guidance, release) -> None:
    release.set()
    guidance._views._behind.shutdown(wait=True)


def test_stop_behind_drops_the_queue_and_forget_the_views(two_threads):
    guidance, cameras, release, built = _queue_held(6)
    guidance.stop_behind()  # the one being built ends; the five waiting never start
    _drain(guidance, release)
    assert len(built) == 1 and len(guidance._views._items) == 1 and not guidance._views._pending
    guidance.prefetch(cameras[1:3])
    guidance.forget(cameras[:2])
    assert len(guidance._views._items) == 1


def test_views_forgotten_while_queued_or_being_built_behind_are_not_kept(two_threads):
    guidance, cameras, release, built = _queue_held(5)
    guidance.forget(cameras[:3])  # camera 0 being built, 1 and 2 queued: a phase gone by
    _drain(guidance, release)
    assert len(built) == 3 and not guidance._views._pending  # 0, 3 and 4 built
    assert len(guidance._views._items) == 2  # 3 and 4 kept, 0 not


def test_a_build_that_fails_behind_fails_where_its_view_is_asked_for(two_threads):
    gaussians = from_mesh(trimesh.creation.icosphere(1), n=200, generator=torch.Generator().manual_seed(0))
    camera = orbit_camera(3.5, 0.0, 70.0, 0.55, 32, 32)
    guidance = SplatGuidance(gaussians, cache_size=4)
    release, _ = _held_behind(guidance, fail=True)
    guidance.build_behind([camera])
    _first_running(guidance)
    threading.Timer(0.2, release.set).start()  # fails while this thread waits for it
    with pytest.raises(RuntimeError, match="render failed"):
        guidance.buffers(camera)
    assert not guidance._views._pending and not guidance._views._items


def test_training_with_views_built_behind_equals_training_on_one_thread(two_threads):
    """With two CPUs a splat's pool views are built on a thread of their own while the steps
    run on the other: the same views, so the same strokes as one thread, bit for bit."""
    from core.training.config import GenerateConfig
    from core.training.trainer import generate

    gaussians = from_mesh(trimesh.creation.icosphere(2), n=800, generator=torch.Generator().manual_seed(0))
    config = GenerateConfig.from_dict(dict(n_paths=4, steps=6, batch=2, resolution=32, camera_every=2,
                                           event_every=1000, preview_size=16, init="points", init_points=256,
                                           min_on_line=0.0))
    results, threads = [], []
    for cpus in (2, 1):
        torch.set_num_threads(cpus)
        guidance = SplatGuidance(gaussians, camera_pool=3)
        built = []
        build = guidance._views._build
        guidance._views._build = lambda cam, b=build, seen=built: seen.append(threading.get_ident()) or b(cam)
        results.append(generate(config, guidance).art.points)
        threads.append(set(built) - {threading.get_ident()})
        assert torch.get_num_threads() == cpus
    assert torch.equal(results[0], results[1])
    assert threads[0] and not threads[1]  # views were built behind with two CPUs only


def test_views_held_for_later_outlast_the_cache_and_are_not_built_again(two_threads):
    gaussians = from_mesh(trimesh.creation.icosphere(2), n=500, generator=torch.Generator().manual_seed(0))
    later = [orbit_camera(3.5, 60.0 * i, 70.0, 0.55, 32, 32) for i in range(3)]
    traffic = [orbit_camera(3.0, 25.0 * i, 95.0, 0.55, 32, 32) for i in range(6)]
    guidance = SplatGuidance(gaussians, cache_size=2)
    release, built = _held_behind(guidance)
    release.set()
    guidance.build_behind(later, most=8, hold=True)
    guidance._views._behind.shutdown(wait=True)
    for cam in traffic:  # six views through a cache of two
        guidance.buffers(cam)
    guidance.prefetch(later)  # held: nothing to build
    views = [guidance.buffers(cam) for cam in later]
    assert len(built) == len(later) + len(traffic)
    _same_as_one_thread(gaussians, views, later)


@pytest.mark.parametrize("cpus, room", [(1, 20), (2, 24)])
def test_a_finished_phases_views_make_room_so_no_view_is_built_twice(cpus, room):
    """The line views (built first, asked again when the finished strokes are judged) stay
    in a cache with room for them, a phase's pool (two with views built behind) and the
    preview, not for every phase's pool: each view is built once."""
    from core.training.config import GenerateConfig
    from core.training.trainer import generate

    before = torch.get_num_threads()
    torch.set_num_threads(cpus)
    try:
        gaussians = from_mesh(trimesh.creation.icosphere(2), n=800, generator=torch.Generator().manual_seed(0))
        guidance = SplatGuidance(gaussians, camera_pool=3, cache_size=room)
        built = []
        build = guidance._views._build
        guidance._views._build = lambda cam: built.append(tuple(cam.c2w.round(9).ravel())) or build(cam)
        config = GenerateConfig.from_dict(dict(n_paths=4, steps=8, batch=2, resolution=32, camera_every=1,
                                               stop_early=False, event_every=1000, preview_size=16))
        generate(config, guidance)
    finally:
        torch.set_num_threads(before)
    assert len(built) >= 16 + 8 * 2 and len(built) == len(set(built))  # line views, 8 phases' poses
