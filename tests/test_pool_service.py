"""The detector service with comparison worker processes reports what the single-worker path reports: the
same simulated pass replayed into a service with ``workers = 1`` (in process) and with ``workers = 2``
(two worker processes, ``detector.pool``), the real ORB pipeline, reports compared frame by frame."""

from __future__ import annotations

import threading
import time

import msgspec
import pytest

from fleet import bus, keys, messages

DURATION = 4.0  # seconds of patrol (20 frames at 5 Hz)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from conftest import fleet_toml

    from fleet import config
    from fleetwatch.sources import write_sim_run

    d = tmp_path_factory.mktemp("poolsvc")
    conf = config.loads(fleet_toml("tcp/127.0.0.1:1", ["r1"]), "t", str(d))
    cams = list(conf.robot("r1").cameras)
    clean, query = d / "clean.mcap", d / "query.mcap"
    write_sim_run(clean, "demo", 0, "r1", cams, kind="reference", duration=DURATION + 2)
    write_sim_run(query, "demo", 0, "r1", cams, kind="query", duration=DURATION)
    return clean, query


def _reports(conf, query, workers: int, collect) -> dict[int, messages.AnomalyReport]:
    from detector import service
    from store import replay

    stop, ready = threading.Event(), threading.Event()
    # max_extrapolate_s 0: every frame waits for its bracketing pose, so its camera pose (and so its
    # reference) does not depend on how the frames and poses interleave in time
    t = threading.Thread(target=service.main, args=(conf, "d1", ["r1"], stop),
                         kwargs=dict(ready_event=ready, service_conf={"workers": workers, "max_extrapolate_s": 0.0}))
    t.start()
    try:
        assert ready.wait(120), "detector did not start"
        with bus.open_session(bus.client_of(conf.bus)) as client:
            col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
            time.sleep(0.3)
            # half speed (2.5 frames/s): the service keeps only each robot's newest frame, so on a loaded
            # machine real time would drop different frames in the two runs and leave few to compare
            n = replay.replay(client, query, conf.site, rate=0.5)
            assert n > 0
            last = -1
            while not col.wait_for(lambda items: len(items) >= 20, 3.0) and len(col.snapshot()) > last:
                last = len(col.snapshot())
            reps = {r.seq: r for r in col.snapshot()}
    finally:
        stop.set()
        t.join(60)
    return reps


def test_worker_processes_report_what_the_single_worker_path_reports(runs, router, write_fleet, collect):
    from store import serve

    clean, query = runs
    conf = write_fleet(router.endpoint, ["r1"], store="record_anomalies = false",
                       detector='backend = "orb"\ndelta = 0.2\nrobots = ["r1"]')
    stop, s_ready = threading.Event(), threading.Event()
    st = threading.Thread(target=serve.main, args=(conf, [clean], stop),
                          kwargs=dict(ready_event=s_ready, serve_conf={"calibration_pairs": 4}))
    st.start()
    try:
        assert s_ready.wait(120)
        one = _reports(conf, query, 1, collect)
        two = _reports(conf, query, 2, collect)
    finally:
        stop.set()
        st.join(60)
    common = sorted(set(one) & set(two))
    assert len(common) >= 15, (sorted(one), sorted(two))

    def what(r: messages.AnomalyReport):
        return (r.report.status, r.report.reason, r.reference_id,
                msgspec.structs.replace(r.report, timings_ms={}))

    differ = [s for s in common if what(one[s]) != what(two[s])]
    assert not differ, [(s, what(one[s])[:3], what(two[s])[:3]) for s in differ[:3]]
    assert any(one[s].report.status == "ok" for s in common)
    assert all("cpu_ms" in two[s].report.timings_ms for s in common if two[s].report.status == "ok")
    # one robot: the other worker is idle, so it matched the next reference ahead (the same reports, above)
    assert any("ahead_cpu_ms" in two[s].report.timings_ms for s in common)
    assert not any("ahead_cpu_ms" in one[s].report.timings_ms for s in common)
