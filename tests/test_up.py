"""``fleetwatch up``: the whole local fleet as the README runs it — real processes, real sim, clean stop."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import alive, descendants, wait_until


@pytest.fixture
def up_config(tmp_path, write_fleet):
    """A small fleet (320×240, ORB) whose clean run is a short simulated pass written beforehand. The router
    and the monitor take ports the system picks (``:0``, bound, never probed) and print the real ones."""
    from fleetwatch.sources import write_sim_run

    conf = write_fleet("tcp/127.0.0.1:0", ["r1", "r2"],
                       detector='backend = "orb"\ndelta = 0.2',
                       store='runs = ["clean.mcap"]',
                       extra=f'[monitor]\nport = 0\ndatabase = "{tmp_path / "monitor.sqlite"}"')
    (tmp_path / "runs").mkdir()
    write_sim_run(tmp_path / "runs" / "clean.mcap", "demo", 0, "r1", list(conf.robot("r1").cameras),
                  kind="reference", duration=20.0)
    return tmp_path / "fleet.toml"


def _start_up(config: Path, marker: Callable[[str], bool]) -> tuple[subprocess.Popen, list[str], threading.Event,
                                                                threading.Thread]:
    """``python -m fleetwatch up`` in its own session; its output lines collected by a thread, and an event
    set at the first line ``marker`` accepts."""
    p = subprocess.Popen([sys.executable, "-m", "fleetwatch", "up", "--config", str(config)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    seen = threading.Event()

    def read() -> None:
        for line in p.stdout:
            lines.append(line)
            if marker(line):
                seen.set()

    t = threading.Thread(target=read, daemon=True)
    t.start()
    return p, lines, seen, t


def test_up_runs_the_fleet_prints_anomalies_and_stops_cleanly_on_sigterm(up_config):
    p, lines, seen, t = _start_up(up_config, lambda line: "anomal" in line and "bbox=" in line)
    try:
        assert seen.wait(90), "no anomaly printed in 90 s:\n" + "".join(lines[-40:])
        p.send_signal(signal.SIGTERM)
        assert p.wait(40) == 0, "".join(lines[-40:])
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    t.join(5)
    out = "".join(lines)
    assert re.search(r"monitor: http://127\.0\.0\.1:[1-9]\d*/", out), out  # the port it really serves on
    assert re.search(r"router listening on tcp/127\.0\.0\.1:[1-9]\d*", out), out
    assert "bus: OPEN — no authentication, no access control" in out  # the demo's bus, said out loud
    assert "stopped (stopped)" in out
    # every child exited by itself (0), none was killed
    tail = [x for x in lines if x.startswith("stopped (")][0]
    assert "None" not in tail and "-9" not in tail and "-15" not in tail, tail
    left = ""
    for _ in range(20):  # multiprocessing's resource tracker leaves when it sees its parent gone
        left = subprocess.run(["ps", "-o", "pid,args", "--no-headers", "-s", str(p.pid)],
                              capture_output=True, text=True).stdout.strip()
        if not left:
            break
        time.sleep(0.25)
    assert left == "", f"children left behind: {left}"


def test_kill_9_of_up_leaves_no_process_behind_and_a_new_up_can_start(up_config):
    """Issue 11: kill -9 of ``fleetwatch up`` left 4 orphans holding the monitor port; now its children die
    with it (parent-death signal + parent sentinel), and the port is free for the next ``up``."""
    p, lines, up, _ = _start_up(up_config, lambda line: line.startswith("robots:"))
    kids: set[int] = set()
    try:
        assert up.wait(90), "the fleet did not come up:\n" + "".join(lines[-40:])
        kids = descendants(p.pid)
        assert len(kids) >= 5, kids  # store, detector, monitor, 2 agents (+ multiprocessing's tracker)
        port = int(re.search(r"monitor: http://127\.0\.0\.1:(\d+)/", "".join(lines)).group(1))
        p.kill()  # SIGKILL: the parent runs no cleanup at all
        p.wait(10)
        wait_until(lambda: not any(alive(k) for k in kids), 30, "the children of a killed `up` to exit")
        import socket

        with socket.socket() as s:  # the monitor's port is free again
            s.bind(("127.0.0.1", port))
    finally:
        for k in kids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGKILL)
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)


def test_up_config_errors_exit_non_zero(tmp_path):
    from fleetwatch.cli import main

    assert main(["up", "--config", str(tmp_path / "missing.toml")]) == 2
    (tmp_path / "fleet.toml").write_text('site = "x"\nrobots = []\n[store]\nruns = ["nope.mcap"]\n')
    assert main(["up", "--config", str(tmp_path / "fleet.toml"), "--no-monitor"]) == 2
    assert main(["up", "--config", str(tmp_path / "fleet.toml"), "--duration", "-1"]) == 2


def test_up_hub_mode_two_detectors_share_robots_from_another_host(tmp_path, write_fleet):
    """``--no-robots --detectors 2``: the hub of a multi-host fleet; a robot joins by ``bus.connect``."""
    import msgspec

    from fleet import bus, keys
    from fleetwatch import procs
    from fleetwatch.sources import write_sim_run
    from fleetwatch.up import main as up_main

    conf = write_fleet("tcp/127.0.0.1:0", ["r1", "r2"], detector='backend = "orb"\ndelta = 0.2',
                       store='runs = ["clean.mcap"]\nrecord_anomalies = false')
    (tmp_path / "runs").mkdir()
    write_sim_run(tmp_path / "runs" / "clean.mcap", "demo", 0, "r1", list(conf.robot("r1").cameras),
                  kind="reference", duration=4.0)
    import io

    out = io.StringIO()
    stop = threading.Event()
    t = threading.Thread(target=up_main, args=(conf, stop),
                         kwargs=dict(monitor=False, robots=False, detectors=2, out=out))
    t.start()
    try:
        end = time.monotonic() + 60
        while "no simulated robots" not in out.getvalue() and time.monotonic() < end and t.is_alive():
            time.sleep(0.2)
        assert "detector d2: up" in out.getvalue(), out.getvalue()
        # another host joins by bus.connect: the endpoint the hub's router printed
        ep = re.search(r"router listening on (\S+)", out.getvalue()).group(1)
        other = msgspec.structs.replace(conf, bus=msgspec.structs.replace(conf.bus, connect=[ep]))
        alive: set[str] = set()
        want = {keys.detector_alive(conf.site, "d1"), keys.detector_alive(conf.site, "d2")}
        with bus.open_session(bus.client_of(other.bus)) as s:
            sub = s.liveliness().declare_subscriber(keys.all_detectors_alive(conf.site),
                                                    lambda smp: alive.add(str(smp.key_expr)), history=True)
            wait_until(lambda: alive >= want, 10, "both detectors' tokens")
            sub.undeclare()
        assert alive == want
    finally:
        stop.set()
        t.join(60)
    assert "stopped (stopped)" in out.getvalue()
    assert not procs.SPAWN.active_children()
