"""Comparison workers in processes (``detector.pool``): the same reports as the in-process pipeline, errors
passed back, a dead worker restarted — and the worker count and device/precision settings resolved."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from detector.synth import make_pair
from fleet.conf import ConfigError


@pytest.fixture(scope="module")
def orb_conf(tmp_path_factory):
    from conftest import fleet_toml

    from fleet import config

    d = tmp_path_factory.mktemp("pool")
    return config.loads(fleet_toml("tcp/127.0.0.1:1", ["r1"], detector='backend = "orb"\npreset = "homography"'),
                        "t", str(d))


@pytest.fixture(scope="module")
def worker(orb_conf):
    from detector.pool import WorkerPipeline

    w = WorkerPipeline(orb_conf, "test-worker")
    yield w
    w.close()


def _same(a, b) -> bool:
    return msgspec.structs.replace(a, timings_ms={}) == msgspec.structs.replace(b, timings_ms={})


def test_worker_process_gives_the_reports_of_the_in_process_pipeline(orb_conf, worker):
    from detector.factory import build_pipeline

    local = build_pipeline(orb_conf, threads=1)
    assert worker.backend.name == "orb" and worker.backend.settings() == local.backend.settings()
    for kind, seed in (("added", 1), ("removed", 2), ("none", 3)):
        p = make_pair(kind, size=(320, 240), seed=seed)
        qf_remote, qf_local = worker.extract(p.query), local.extract(p.query)
        assert np.array_equal(qf_remote.keypoints, qf_local.keypoints)
        assert np.array_equal(qf_remote.descriptors, qf_local.descriptors)
        rf = local.extract(p.ref)
        r_remote = worker.compare(p.ref, p.query, rf, qf_remote, 0.2)
        r_local = local.compare(p.ref, p.query, rf, qf_local, 0.2)
        assert r_remote.status == "ok" and _same(r_remote, r_local)
    assert worker.cpu_ms() > 0


def test_worker_passes_errors_back_and_keeps_serving(worker):
    from detector.features import FeatureError

    with pytest.raises(FeatureError, match="dtype"):
        worker.extract(np.zeros((64, 64), np.float32))
    p = make_pair("added", size=(320, 240), seed=4)
    qf = worker.extract(p.query)
    assert len(qf) > 0  # the same process answers the next call
    # the camera's calibrated method travels to the worker with the comparison (and is checked there)
    with pytest.raises(ConfigError, match="method override must be"):
        worker.compare(p.ref, p.query, None, qf, 0.2, method="magic")
    assert worker.compare(p.ref, p.query, None, qf, 0.2, method="homography").status == "ok"
    assert worker.restarts == 0


def test_a_killed_worker_fails_one_call_and_is_restarted(orb_conf):
    from detector.pool import WorkerError, WorkerPipeline

    w = WorkerPipeline(orb_conf, "test-victim")
    try:
        p = make_pair("added", size=(320, 240), seed=5)
        w._proc.kill()
        w._proc.join(5)
        first = w.extract(p.query)  # noticed before sending: started again, the call succeeds
        assert w.restarts == 1 and len(first) > 0
        w._conn.close()  # a pipe broken mid-flight: that call fails with the reason, the next one works
        with pytest.raises((WorkerError, OSError)):
            w.extract(p.query)
        assert len(w.extract(p.query)) == len(first)
    finally:
        w.close()


def test_worker_count_resolution(monkeypatch):
    from detector import pool

    monkeypatch.setattr(pool, "usable_cores", lambda: 6)
    assert pool.resolve_workers("auto") == 6
    assert pool.resolve_workers(3) == 3
    for bad in (0, -1, True, "two", 1.5):
        with pytest.raises(ConfigError, match="workers"):
            pool.resolve_workers(bad)


def test_fleet_toml_workers_and_device_are_checked():
    from conftest import fleet_toml

    from fleet import config

    for bad, what in (('workers = 0', "workers"), ('device = "gpu"', "device")):
        with pytest.raises(ConfigError, match=what):
            config.loads(fleet_toml("tcp/127.0.0.1:1", ["r1"], detector=bad), "t", ".")
    c = config.loads(fleet_toml("tcp/127.0.0.1:1", ["r1"]), "t", ".")
    assert c.detector.workers == "auto" and c.detector.device == "auto"


def test_worker_compare_traced_returns_the_keypoint_status(orb_conf, worker):
    from detector.factory import build_pipeline

    local = build_pipeline(orb_conf, threads=1)
    p = make_pair("added", size=(320, 240), seed=6)
    rf, qf = local.extract(p.ref), local.extract(p.query)
    rep, trace = worker.compare_traced(p.ref, p.query, rf, qf, 0.2)
    rep_l, trace_l = local.compare_traced(p.ref, p.query, rf, qf, 0.2)
    assert _same(rep, rep_l)
    assert np.array_equal(trace.query_kp, trace_l.query_kp)
    assert np.array_equal(trace.query_matched, trace_l.query_matched)


def test_a_comparison_from_matches_made_by_another_worker_is_the_same_comparison(orb_conf, worker):
    """Matching ahead (``detector.compare.Spares``): a worker's ``match`` gives the in-process backend's
    matches, and a comparison given them reports what it reports when it matches itself; matches given with
    features it must extract itself are not used. The worker's CPU count is per calling thread."""
    import threading

    from detector.factory import build_pipeline

    local = build_pipeline(orb_conf, threads=1)
    p = make_pair("added", size=(320, 240), seed=7)
    rf, qf = local.extract(p.ref), local.extract(p.query)
    m_remote, m_local = worker.match(rf, qf), local.backend.match(rf, qf)
    assert len(m_local) > 20
    for f in ("ref", "query", "confidence"):
        assert np.array_equal(getattr(m_remote, f), getattr(m_local, f))
    plain, trace = local.compare_traced(p.ref, p.query, rf, qf, 0.2)
    given, trace_given = local.compare_traced(p.ref, p.query, rf, qf, 0.2, matches=m_remote)
    assert plain.status == "ok" and plain.regions and _same(given, plain)
    assert np.array_equal(trace.query_matched, trace_given.query_matched)
    remote, _ = worker.compare_traced(p.ref, p.query, rf, qf, 0.2, matches=m_remote)
    assert _same(remote, plain)
    wrong = m_local.above(0.99)  # other matches are used as given…
    assert not _same(local.compare_traced(p.ref, p.query, rf, qf, 0.2, matches=wrong)[0], plain)
    # …but not with features extracted here (they are of the given features): matched anew
    assert _same(local.compare_traced(p.ref, p.query, None, qf, 0.2, matches=wrong)[0], plain)
    mine = worker.cpu_ms()
    other = []
    t = threading.Thread(target=lambda: (worker.match(rf, qf), other.append(worker.cpu_ms())))
    t.start()
    t.join(60)
    assert other and other[0] > 0 and worker.cpu_ms() == mine
