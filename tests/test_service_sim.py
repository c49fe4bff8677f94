"""End to end on the simulator: a clean run in the store, a query run with injected changes replayed into the
bus, the real pipeline (ORB, 320×240) in the detector service — reports checked against ground truth."""

from __future__ import annotations

import threading

import pytest

from fleet import bus, keys, messages

DURATION = 6.0  # seconds of patrol (30 frames at 5 Hz)


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory):
    """Clean and query runs of sim site ``demo`` for r1 (320×240), and the query run's ground truth by seq."""
    from conftest import fleet_toml

    from agents.sources import SimSource
    from fleet import config
    from fleetwatch.sources import write_sim_run

    d = tmp_path_factory.mktemp("sim")
    conf = config.loads(fleet_toml("tcp/127.0.0.1:1", ["r1"]), "t", str(d))
    cams = list(conf.robot("r1").cameras)
    clean, query, again = d / "clean.mcap", d / "query.mcap", d / "again.mcap"
    write_sim_run(clean, "demo", 0, "r1", cams, kind="reference", duration=DURATION)
    write_sim_run(query, "demo", 0, "r1", cams, kind="query", duration=DURATION)
    # a second clean pass (other sensor noise): nothing changed, so its frames should stay quiet
    write_sim_run(again, "demo", 0, "r1", cams, kind="reference", run_seed=1, duration=4.0)
    run = SimSource("sim:demo", "demo", seed=0, kind="query", duration=DURATION,
                    cameras={c.name: (c.intrinsics, c.extrinsics, c.rate_hz) for c in cams}).runs["front"]
    gt = {i: [g.bbox for g in run.frame(i).gt] for i in range(len(run))}
    return clean, query, again, gt


def _overlaps(a, b) -> bool:
    return min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])


def test_replayed_query_run_reports_match_ground_truth(sim_runs, router, write_fleet, collect):
    from detector import service
    from store import replay, serve

    clean, query, again, gt = sim_runs
    assert sum(1 for v in gt.values() if v) >= 5, "the query run should contain visible changes"
    conf = write_fleet(router.endpoint, ["r1", "r2"], store="record_anomalies = false",
                       # ORB's documented Δ: the store's self-calibration is tested in test_store_serve
                       detector='backend = "orb"\ndelta = 0.2')
    stop, s_ready, d_ready = threading.Event(), threading.Event(), threading.Event()
    ts = [threading.Thread(target=serve.main, args=(conf, [clean], stop),
                           kwargs=dict(ready_event=s_ready, serve_conf={"calibration_pairs": 4}))]
    ts[0].start()
    try:
        assert s_ready.wait(120)
        ts.append(threading.Thread(target=service.main, args=(conf, "d1", None, stop),
                                   kwargs=dict(ready_event=d_ready, service_conf={"handover_s": 0.2})))
        ts[1].start()
        assert d_ready.wait(60)
        with bus.open_session(bus.client_of(conf.bus)) as client:
            col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
            import time

            time.sleep(0.5)  # the hand-over grace: the detector takes r1 0.2 s after it is up
            replay.replay(client, query, conf.site, rate=1.0)
            n_again = replay.replay(client, again, conf.site, rate=1.0, as_robot="r2")
            assert n_again > 0
            # all frames, or what arrived until the stream went quiet (a loaded machine may drop a few:
            # newest frame wins in the service's mailbox — counted, and not what this test is about)
            last = -1
            while not col.wait_for(lambda items: len(items) >= len(gt) + 20, 3.0) and len(col.snapshot()) > last:
                last = len(col.snapshot())
            reps = {r.seq: r for r in col.snapshot() if r.robot_id == "r1"}
            quiet_pass = [r for r in col.snapshot() if r.robot_id == "r2"]
    finally:
        stop.set()
        for t in ts:
            t.join(60)
    assert set(reps) <= set(gt) and len(reps) >= 0.8 * len(gt) and len(quiet_pass) >= 12
    lat = sorted(r.latency_ms for r in reps.values())
    print(f"latency p50 {lat[len(lat) // 2]:.0f} ms, pipeline p50 "
          f"{sorted(r.report.timings_ms.get('pipeline_ms', 0) for r in reps.values())[len(lat) // 2]:.0f} ms")
    ok = [r for r in reps.values() if r.report.status == "ok"]
    assert len(ok) >= 0.8 * len(reps), [r.report.reason for r in reps.values() if r.report.status != "ok"]
    with_gt = [r for r in ok if gt[r.seq]]
    clean_frames = [r for r in ok if not gt[r.seq]]
    hit = [r for r in with_gt if any(_overlaps(g.bbox, b) for g in r.report.regions for b in gt[r.seq])]
    clean_frames += [r for r in quiet_pass if r.report.status == "ok"]
    quiet = [r for r in clean_frames if not r.report.regions]
    print(f"frames with changes: {len(hit)}/{len(with_gt)} found; change-free: {len(quiet)}/{len(clean_frames)} quiet")
    assert with_gt and len(hit) >= 0.5 * len(with_gt)
    assert len(clean_frames) >= 10 and len(quiet) >= 0.6 * len(clean_frames)
    for r in ok:
        assert r.camera_pose is not None and r.reference_pose is not None and 0 <= r.report.delta < 1
        if r.report.regions:
            assert r.query_jpeg and r.reference_jpeg
