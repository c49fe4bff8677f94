"""The first start of ``fleetwatch up`` says what it is doing: progress lines for every slow step, the
``FleetStatus`` on the bus, and the monitor's "preparing" state from it."""

from __future__ import annotations

import io
from pathlib import Path

from fleet import messages


class _Pub:
    def __init__(self) -> None:
        self.sent: list[messages.FleetStatus] = []

    def put(self, data: bytes) -> None:
        self.sent.append(messages.decode(data, messages.FleetStatus))

    def undeclare(self) -> None:
        pass


class _Session:
    def __init__(self) -> None:
        self.pub = _Pub()
        self.keys: list[str] = []

    def declare_publisher(self, key: str) -> _Pub:
        self.keys.append(key)
        return self.pub


def test_progress_lines_name_each_step_with_done_total_and_time_left():
    from fleetwatch.up import Startup

    out = io.StringIO()
    s = _Session()
    st = Startup(out, s, "site1", every_s=0.0)
    st.step("clean run")
    for i in range(1, 5):
        st.step("store: reference features (orb)", i, 4)
    st.step("store: self-calibrating Δ and eps (orb)", 1, 1)
    st.running()
    lines = out.getvalue().splitlines()
    assert lines[0].strip().startswith("clean run")
    assert any("store: reference features (orb): 2/4 (50 %)" in x for x in lines), lines
    assert any("4/4 (100 %)" in x for x in lines)
    assert any("self-calibrating" in x for x in lines)
    assert s.keys == ["fleet/@v1/site1/fleet/status"]
    states = [m.state for m in s.pub.sent]
    assert states[0] == "preparing" and states[-1] == "running"
    assert any(m.step.startswith("store: reference features") and m.total == 4 for m in s.pub.sent)


def test_progress_lines_are_rate_limited_but_steps_and_ends_always_print():
    from fleetwatch.up import Startup

    out = io.StringIO()
    st = Startup(out, None, every_s=3600.0)  # no session: console only
    for i in range(1, 101):
        st.step("store: reference features (orb)", i, 100)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and "1/100" in lines[0] and "100/100" in lines[1], lines


def test_store_prepare_reports_progress_for_features_and_calibration(tmp_path):
    from conftest import fleet_toml

    from fleet import config
    from fleetwatch.sources import write_sim_run
    from store.serve import ReferenceStore, load_run

    conf = config.loads(fleet_toml("tcp/127.0.0.1:1", ["r1"], detector='backend = "orb"'), "t", str(tmp_path))
    run = tmp_path / "clean.mcap"
    write_sim_run(run, "demo", 0, "r1", list(conf.robot("r1").cameras), kind="reference", duration=3.0)
    store = ReferenceStore(load_run(run, conf), conf, {"cache": False, "calibration_pairs": 4})
    seen: list[tuple[str, int, int]] = []
    assert store.prepare("orb", progress=lambda step, d, n: seen.append((step, d, n)))
    feats = [x for x in seen if x[0].startswith("reference features")]
    assert [d for _, d, _ in feats] == list(range(0, len(store) + 1)) and feats[-1][2] == len(store)
    assert seen[-1][0].startswith("self-calibrating") and seen[-1][1] == seen[-1][2] == 1


def test_monitor_shows_preparing_until_the_fleet_runs(tmp_path: Path):
    from monitor import server
    from monitor.db import Database

    db = Database.open(str(tmp_path / "m.sqlite"))
    try:
        mon = server.Monitor(db, dict(server.default_conf), {"r1": ["front"]}, "s")
        assert mon.status()["fleet"] is None  # a monitor started on its own knows nothing of a start-up
        key = "fleet/@v1/s/fleet/status"
        mon.on_fleet_status(key, messages.encode(messages.FleetStatus("preparing", "store: reference features",
                                                                      12, 40, 1.0)))
        f = mon.status()["fleet"]
        assert f["state"] == "preparing" and (f["step"], f["done"], f["total"]) == ("store: reference features",
                                                                                   12, 40)
        mon.on_fleet_status(key, b"\x00garbage")  # a bad message is counted, the state stays
        assert mon.status()["counters"]["malformed"] == 1 and mon.status()["fleet"]["state"] == "preparing"
        mon.on_fleet_status(key, messages.encode(messages.FleetStatus("running")))
        assert mon.status()["fleet"]["state"] == "running"
    finally:
        db.close()


def test_the_page_has_the_preparing_banner():
    root = Path(__file__).resolve().parents[1] / "monitor" / "static"
    assert 'data-testid="preparing"' in (root / "index.html").read_text()
    assert "preparing: ${f.step}" in (root / "app.js").read_text()


def test_a_finished_step_prints_once_however_often_it_is_polled():
    from fleetwatch.up import Startup

    out = io.StringIO()
    st = Startup(out, None, every_s=0.0)
    for _ in range(5):
        st.step("store: reference features (orb)", 10, 10)
    assert len(out.getvalue().splitlines()) == 1


def test_rendering_the_clean_run_reports_frames_done_of_total(tmp_path):
    from conftest import fleet_toml

    from fleet import config
    from fleetwatch.sources import write_sim_run

    conf = config.loads(fleet_toml("tcp/127.0.0.1:1", ["r1"]), "t", str(tmp_path))
    seen: list[tuple[int, int]] = []
    counts = write_sim_run(tmp_path / "c.mcap", "demo", 0, "r1", list(conf.robot("r1").cameras), kind="reference",
                           duration=2.0, progress=lambda d, n: seen.append((d, n)))
    assert seen and seen[-1] == (counts.frames, counts.frames)
    assert [d for d, _ in seen] == list(range(1, counts.frames + 1))


def test_the_clean_run_rendered_on_every_core_is_the_same_run(tmp_path):
    """The first start renders its clean run in one process per core: what the store then loads must
    not depend on how many rendered it (each frame's noise is seeded by its index)."""
    from conftest import fleet_toml
    from mcap.reader import make_reader

    from fleet import config
    from fleetwatch.sources import write_sim_run

    conf = config.loads(fleet_toml("tcp/127.0.0.1:1", ["r1"]), "t", str(tmp_path))
    cams = list(conf.robot("r1").cameras)
    done: list[tuple[int, int]] = []
    one = write_sim_run(tmp_path / "one.mcap", "demo", 0, "r1", cams, kind="reference", duration=3.0)
    two = write_sim_run(tmp_path / "two.mcap", "demo", 0, "r1", cams, kind="reference", duration=3.0, workers=2,
                        progress=lambda d, n: done.append((d, n)))

    def messages_of(path: Path) -> list[tuple[str, int, bytes]]:
        with path.open("rb") as f:
            return [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages()]

    assert one.frames == two.frames > 10 and one.poses == two.poses
    assert messages_of(tmp_path / "one.mcap") == messages_of(tmp_path / "two.mcap")
    assert done and done[-1] == (two.frames, two.frames)
