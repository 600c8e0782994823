"""Concurrency: planner threads in process and planner processes' socket clients hammer queries
while one thread integrates. No exception, and no torn answer: every answer equals the map after
some whole number of frames (computed beforehand on a twin map), and per caller the map only
moves forward. With the memory bound on, each frame is published whole and then its eviction step
is applied in one swap: the answers are one of those whole states."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import nbx_edge
from nbx_edge.frames import R_BODY_CAM_FORWARD, make_transform
from nbx_edge.service import QueryService

from fault_helpers import SMALL, make_edge, small_depth

N_FRAMES = 4


def _frames():
    return [(small_depth(i), make_transform(R_BODY_CAM_FORWARD, [0.5 + 0.4 * i, 0.5 + 0.3 * i, -1.5]))
            for i in range(N_FRAMES)]


def _probes(seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-0.5, -1.5, -3.0], [5.0, 3.5, 0.0], (1500, 3))
    a = rng.uniform([0.0, -1.0, -2.0], [3.0, 2.5, -1.0], (200, 3))
    segs = np.stack([a, a + rng.normal(0, 0.6, (200, 3))], 1)
    dirs = rng.normal(0, 1, (72, 3))
    return pts, segs, dirs


def _answers(q, pts, segs, dirs):
    """One caller's view of the map: (occupancy state, is_free answers, ray ranges) as bytes."""
    return {"occ": q.occupancy(pts)[1].tobytes(), "free": np.asarray(q.is_free_batch(segs, 0.2)).tobytes(),
            "rays": None if not hasattr(q, "ray_ranges") else
            q.ray_ranges(np.array([0.5, 0.5, -1.5]), dirs, 4.0)[0].tobytes()}


@pytest.mark.parametrize("bound", [{}, {"max_voxels": 10}], ids=["unbounded", "evicting"])
def test_threads_and_socket_clients_during_integration(tmp_path, bound):
    """(evicting: the memory bound drops voxels during the run: same guarantees.)"""
    frames = _frames()
    pts, segs, dirs = _probes()
    ref = make_edge(**bound)
    states = [_answers(ref, pts, segs, dirs)]
    for depth, T in frames:
        # a frame is published whole, then the memory bound is applied (a second whole state)
        ref.config.max_voxels = 0
        ref.integrate(depth, T, SMALL)
        states.append(_answers(ref, pts, segs, dirs))
        if bound:
            ref.config.max_voxels = bound["max_voxels"]
            ref._evict((ref.config.network_from_map @ T)[:3, 3])
            states.append(_answers(ref, pts, segs, dirs))
    assert len({s["occ"] for s in states}) >= 3  # the frames do change what queries see

    if bound:
        assert ref.stats()["voxels_evicted_total"] > 0
    edge = make_edge(**bound)
    svc = QueryService(edge, f"unix:{tmp_path / 'q.sock'}").start()
    done = threading.Event()
    errors, seen, latency = [], {}, []

    def planner(name, make_client):
        client = make_client()
        out = seen.setdefault(name, [])
        try:
            while not done.is_set():
                t0 = time.perf_counter()
                a = _answers(client, pts, segs, dirs)
                latency.append(time.perf_counter() - t0)
                out.append(a)
                time.sleep(0.002)  # hammer, but leave the shared machine some air
        except Exception as e:  # reported below
            errors.append((name, repr(e)))
        finally:
            if client is not edge:
                client.close()

    threads = [threading.Thread(target=planner, args=(f"thread{i}", lambda: edge)) for i in range(3)]
    threads += [threading.Thread(target=planner, args=(f"socket{i}", lambda: nbx_edge.connect(svc.address)))
                for i in range(2)]
    for t in threads:
        t.start()
    try:
        for depth, T in frames:
            edge.integrate(depth, T, SMALL)
            time.sleep(0.1)
        time.sleep(0.3)
    finally:
        done.set()
        for t in threads:
            t.join(60)
        svc.stop()
    assert not errors, errors
    assert not any(t.is_alive() for t in threads)
    n_answers = 0
    for name, answers in seen.items():
        for kind in ("occ", "free", "rays"):
            idx = []
            for a in answers:
                if a[kind] is None:
                    continue
                ref_idx = [k for k, s in enumerate(states) if s[kind] == a[kind]]
                assert ref_idx, f"{name}: a {kind} answer that no whole-frame map gives (torn)"
                idx.append(ref_idx)
            # the map only moves forward: some choice of matching states is non-decreasing
            lo = 0
            for cand in idx:
                ok = [k for k in cand if k >= lo]
                assert ok, f"{name}: {kind} answers went back in time"
                lo = min(ok)
            n_answers += len(idx)
        assert len(answers) >= 2, name
    assert _answers(edge, pts, segs, dirs) == states[-1]
    lat = np.array(latency)
    print(f"concurrency: {len(seen)} callers, {n_answers} answers checked, query-set latency p50 "
          f"{1e3 * np.median(lat):.1f} ms, max {1e3 * lat.max():.1f} ms")
