"""``fleetwatch up``: the whole fleet on one machine — router, store, detector, simulated robots, monitor.

Processes (all children start with ``spawn``: a Zenoh session must never be forked):

- this process: the **router** (a router-mode Zenoh session listening on ``bus.listen``; no ``zenohd``
  needed; a ``:0`` port is resolved to the one the system bound, and the children join that), with the
  roles of ``[bus.acl]`` when enabled (``fleet.roles``; one printed line says whether the bus is open or
  what protects it), and the console: every anomaly report with regions is printed as it arrives;
- ``store``: ``store.serve`` with the simulated clean run, written on first start into ``store.root``
  (``fleetwatch.sources.write_sim_run``), or the runs listed in ``store.runs``;
- ``detector-d1`` (… ``--detectors N``): ``detector.service``; several share the robots by rendezvous
  hashing (more can join from other hosts: ``fleetwatch detect-service --id d3``);
- ``agent-r1``, ``agent-r2``…: one simulated robot per ``[[robots]]`` entry, patrolling the query pass of
  the simulated site (with injected changes) in a loop — every other robot starts half-way round;
- ``monitor``: the web page (``monitor.server``) unless ``--no-monitor``.

``--listen EP`` replaces ``bus.listen`` (where the router listens; a ``:0`` port takes any free one),
``--connect EP`` replaces ``bus.connect`` (where the services join it). ``--no-robots`` makes this host
the hub of a multi-host fleet: router, store, detectors and monitor, with
real robots (``fleetwatch agent``) and more detectors connecting to ``bus.connect`` from other hosts.

Each child joins as its own identity (``store``, ``detector-d1``, ``monitor``, ``robot-r1``…: its
certificate and username); every certificate and password they need is checked before the clean run is
simulated, so a missing file is an error in the first second, not after minutes.

Ctrl-C / SIGTERM: the agents stop first (no new frames), then the detector (finishes its frame), the
monitor and the store; the router closes last; exit code 0. A child that dies stops the fleet with code 1.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from fleet import messages
from fleet.conf import ConfigError
from fleet.config import FleetConfig
from fleetwatch import args as common

log = logging.getLogger(__name__)


def router_conf(conf: FleetConfig, listen: list[str] | None = None) -> FleetConfig:
    """The config every child uses: ``bus.mode = "router"`` at the router's ``listen`` endpoints (default:
    ``bus.listen``, else ``tcp/127.0.0.1:7447``)."""
    import msgspec

    listen = list(listen or conf.bus.listen) or ["tcp/127.0.0.1:7447"]
    return msgspec.structs.replace(conf, bus=msgspec.structs.replace(conf.bus, mode="router", listen=listen))


def clean_runs(conf: FleetConfig, sim_site: str, seed: int, duration: float | None, out: TextIO,
               progress: Any = None) -> list[Path]:
    """The store's clean runs: ``store.runs`` if listed (they must exist), else the simulated one
    (``progress(done, total)`` per rendered frame)."""
    root = conf.path(conf.store.root)
    if conf.store.runs:
        paths = [root / r for r in conf.store.runs]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise ConfigError(f"store.runs lists files that do not exist: {missing}")
        return paths
    robot = conf.robots[0]
    tag = "-".join(f"{c.name}{c.intrinsics.width}x{c.intrinsics.height}" for c in robot.cameras)
    path = root / f"clean-sim-{sim_site}-seed{seed}-{robot.robot_id}-{tag}.mcap"
    if not path.is_file():
        from fleetwatch.sources import write_sim_run

        print(f"first start: simulating a clean run of site {sim_site!r} → {path} …", file=out, flush=True)
        t0 = time.monotonic()
        tmp = path.with_suffix(".partial.mcap")
        counts = write_sim_run(tmp, sim_site, seed, robot.robot_id, list(robot.cameras), kind="reference",
                               pose_rate_hz=robot.pose_rate_hz, duration=duration, progress=progress,
                               workers=os.cpu_count() or 1)  # the first start's slowest step: every core
        tmp.replace(path)
        print(f"  {counts.frames} frames, {counts.poses} poses in {time.monotonic() - t0:.0f} s", file=out, flush=True)
    return [path]


def format_report(rep: messages.AnomalyReport) -> str | None:
    """One console line per report with regions, or a cannot-compare reason; None for a clean frame."""
    r = rep.report
    if r.status != "ok":
        return f"{rep.robot_id}/{rep.camera} #{rep.seq}: cannot compare — {r.reason}"
    if not r.regions:
        return None
    parts = [f"{g.label or g.kind} bbox={list(g.bbox)} score={g.score:.2f}" for g in r.regions]
    return f"{rep.robot_id}/{rep.camera} #{rep.seq}: {len(r.regions)} anomal{'y' if len(r.regions) == 1 else 'ies'}: " \
           + "; ".join(parts) + f"  ({rep.latency_ms:.0f} ms)"


class _Printer:
    """Prints reports as they arrive; repeated cannot-compare reasons only once per 100."""

    def __init__(self, out: TextIO) -> None:
        self.out = out
        self.lock = threading.Lock()
        self.reports = 0
        self.anomalous = 0
        self.reasons: dict[str, int] = {}

    def __call__(self, sample: Any) -> None:
        try:
            rep = messages.decode(sample.payload.to_bytes(), messages.AnomalyReport)
        except messages.MessageError as e:
            log.warning("undecodable report on %s: %s", sample.key_expr, e)
            return
        line = format_report(rep)
        with self.lock:
            self.reports += 1
            if rep.report.status != "ok":
                key = rep.report.reason.split(":")[0][:60]
                n = self.reasons[key] = self.reasons.get(key, 0) + 1
                if n % 100 != 1:
                    return
            elif rep.report.regions:
                self.anomalous += 1
            if line:
                print(line, file=self.out, flush=True)


class Startup:
    """What a (first) start is doing, told as it happens: a console line when a slow step begins, every
    ``every_s`` seconds while it runs (done / total, elapsed, time left) and when it ends — and the same as a
    ``FleetStatus`` ("preparing", then "running") on the bus, which the monitor shows from its first seconds."""

    def __init__(self, out: TextIO, session: Any = None, site: str = "", every_s: float = 3.0) -> None:
        self.out, self.every_s = out, every_s
        self._pub = None
        if session is not None:
            from fleet import keys

            self._pub = session.declare_publisher(keys.fleet_status(site))
        self._step = ""
        self._t_step = self._t_line = self._t_pub = time.monotonic()
        self._last: tuple[str, int, int] = ("", 0, 0)

    def _publish(self, state: str, step: str, done: int, total: int) -> None:
        if self._pub is None:
            return
        try:
            self._pub.put(messages.encode(messages.FleetStatus(state, step, done, total, time.time())))
        except Exception:  # noqa: BLE001 - the banner is advice: never stop the start for it
            log.debug("publishing the fleet status failed", exc_info=True)

    def step(self, step: str, done: int = 0, total: int = 0) -> None:
        """Progress of ``step``; prints when it begins, ends, or ``every_s`` has passed."""
        now = time.monotonic()
        new = step != self._step
        if new:
            self._step, self._t_step = step, now
        finished = total > 0 and done >= total and (step, done, total) != self._last  # an end prints once
        if new or finished or (now - self._t_line >= self.every_s and not (total > 0 and done >= total)):
            self._t_line = now
            el = now - self._t_step
            if total > 0:
                left = f", about {el / done * (total - done):.0f} s left" if 0 < done < total and el > 1 else ""
                line = f"  {step}: {done}/{total} ({100 * done / total:.0f} %), {el:.0f} s{left}"
            else:
                line = f"  {step} … {el:.0f} s"
            print(line, file=self.out, flush=True)
        if new or finished or now - self._t_pub >= 0.5:  # the monitor's banner: twice a second at most
            self._t_pub = now
            self._publish("preparing", step, done, total)
        self._last = (step, done, total)

    def tick(self) -> None:
        """The every-few-seconds line of the step in progress (called while waiting for a child)."""
        self.step(*self._last)

    def running(self) -> None:
        self._publish("running", "", 0, 0)

    def close(self) -> None:
        if self._pub is not None:
            try:
                self._pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._pub = None


def main(conf: FleetConfig, stop_event: Any = None, *, duration: float | None = None, monitor: bool = True,
         sim_site: str = "demo", seed: int = 0, clean_duration: float | None = None, out: TextIO = sys.stdout,
         startup_timeout: float = 600.0, robots: bool = True, detectors: int = 1) -> int:
    """Run the local fleet until ``stop_event``, ``duration`` seconds, or a child's death (→ 1).

    Start order: router, monitor (reachable at once, "preparing" until the fleet runs), clean run, store
    (features and calibration, with progress), detectors, robots."""
    import importlib.util
    import queue as queue_mod

    from fleet import bus, keys, roles
    from fleetwatch import procs

    if not conf.robots:
        raise ConfigError("fleetwatch up needs at least one [[robots]] entry in the config")
    if detectors < 1:
        raise ConfigError(f"--detectors {detectors}: expected at least 1")
    conf = router_conf(conf)
    dids = [f"d{i + 1}" for i in range(detectors)]
    members = [roles.STORE, *(roles.detector(d) for d in dids), *([roles.MONITOR] if monitor else []),
               *((roles.robot(r.robot_id) for r in conf.robots) if robots else [])]
    acl = None
    if conf.bus.acl.enabled:
        unknown = [d for d in dids if d not in conf.bus.acl.detectors]
        if unknown:
            raise ConfigError(f"--detectors {detectors}: detector ids {unknown} are not in bus.acl.detectors "
                              f"{conf.bus.acl.detectors}; the router would give them no role")
        acl = roles.access_control(conf)
    roles.check_files(conf, members)  # certificates and passwords: before the slow clean-run simulation
    if monitor and importlib.util.find_spec("monitor.server") is not None:  # its settings, before anything slow
        from monitor import auth, server

        mconf = server.monitor_conf(conf)
        if mconf["accounts"]:
            auth.read_accounts(mconf["accounts"])
    check_detector_conf(conf)
    busy = busy_ports(conf, monitor)
    if busy:  # before anything slow: name the process holding the port (often an earlier ``up``)
        raise ConfigError("; ".join(busy))
    stop_event = stop_event or threading.Event()
    if conf.store.runs:  # listed runs that do not exist: an error before anything starts
        clean_runs(conf, sim_site, seed, clean_duration, out)
    t_start = time.monotonic()
    # the router only listens: ``bus.connect`` is where the *clients* (children, other hosts) join it
    with bus.open_router(conf.bus, access_control=acl) as router:
        if any(e.endswith(":0") for e in conf.bus.listen):  # the children join the port the system bound
            conf = router_conf(conf, bus.bound_endpoints(router))
        print(f"router listening on {', '.join(conf.bus.listen)} (site {conf.site!r})", file=out, flush=True)
        print(roles.describe(conf), file=out, flush=True)
        printer = _Printer(out)
        sub = router.declare_subscriber(keys.all_anomalies(conf.site), printer)
        startup = Startup(out, router, conf.site)
        children: list[tuple[Any, Any]] = []
        reason = "ready"
        try:
            if monitor:  # first: the page is reachable while the rest prepares
                if importlib.util.find_spec("monitor.server") is None:
                    print("monitor: not installed in this build; skipping", file=out, flush=True)
                else:
                    from monitor import server

                    ready = procs.SPAWN.Event()
                    url = procs.SPAWN.Queue(1)
                    children.append(procs.spawn(server.main, roles.as_member(conf, roles.MONITOR), name="monitor",
                                                ready_event=ready, url_out=url))
                    reason = _wait_ready(ready, children, stop_event, 60.0, "monitor")
                    if reason == "ready":
                        print(f"monitor: {url.get(timeout=5)} (shows \"preparing\" until the fleet runs)", file=out,
                              flush=True)
            runs: list[Path] = []
            if reason == "ready":
                startup.step("clean run")
                runs = clean_runs(conf, sim_site, seed, clean_duration, out,
                                  progress=lambda d, n: startup.step("clean run: rendering frames", d, n))
            if reason == "ready":
                from store import serve

                ready = procs.SPAWN.Event()
                progress = procs.SPAWN.Queue(1000)
                children.append(procs.spawn(serve.main, roles.as_member(conf, roles.STORE), [str(p) for p in runs],
                                            name="store", ready_event=ready, progress_out=progress))
                print(f"store: loading the clean run, extracting reference features ({conf.detector.backend}) and "
                      "self-calibrating Δ — cached beside the run, so only the first start is slow …", file=out,
                      flush=True)
                startup.step("store: starting")

                def drain() -> None:
                    while True:
                        try:
                            step, done, total = progress.get_nowait()
                        except queue_mod.Empty:
                            break
                        startup.step(f"store: {step}", done, total)
                    startup.tick()

                reason = _wait_ready(ready, children, stop_event, startup_timeout, "store", poll=drain)
                if reason == "ready":
                    print("store: ready", file=out, flush=True)
            if reason == "ready":
                from detector import service
                from detector.pool import usable_cores

                # detectors on this host share its cores: each gets its share of comparison workers
                sconf = None if detectors == 1 else {"workers": max(1, usable_cores() // detectors)}
                for did in dids:  # several share the robots (rendezvous hashing, hand-over)
                    ready = procs.SPAWN.Event()
                    children.append(procs.spawn(service.main, roles.as_member(conf, roles.detector(did)), did, None,
                                                name=f"detector-{did}", ready_event=ready, service_conf=sconf))
                    startup.step(f"detector {did}: loading models and comparison workers")
                    reason = _wait_ready(ready, children, stop_event, startup_timeout, f"detector {did}",
                                         poll=startup.tick)
                    if reason != "ready":
                        break
                    print(f"detector {did}: up", file=out, flush=True)
            if reason == "ready":
                print(f"ready in {time.monotonic() - t_start:.0f} s", file=out, flush=True)
                startup.running()
            if reason == "ready" and not robots:
                print("no simulated robots (--no-robots): robots join at "
                      f"{', '.join(conf.bus.connect or conf.bus.listen)}; Ctrl-C stops", file=out, flush=True)
                reason = procs.wait(stop_event, duration, alive=[p for p, _ in children])
            elif reason == "ready":
                from agents import agent
                from fleetwatch.sources import open_source

                for i, r in enumerate(conf.robots):  # every other robot starts half-way round the loop
                    path = "main" if i % 2 == 0 else "second"
                    children.append(procs.spawn(agent.main, roles.as_member(conf, roles.robot(r.robot_id)), r.robot_id,
                                                f"sim:{sim_site}:seed={seed}:kind=query:path={path}",
                                                name=f"agent-{r.robot_id}", agent_conf={"loop": True},
                                                opener=open_source))
                print(f"robots: {', '.join(r.robot_id for r in conf.robots)} patrolling sim site {sim_site!r}; "
                      "anomalies appear below (Ctrl-C stops)", file=out, flush=True)
                reason = procs.wait(stop_event, duration, alive=[p for p, _ in children])
        finally:
            # agents first (no new frames), then the detector (finishes its frame), monitor, store
            def group(pe: tuple[Any, Any]) -> int:
                name = pe[0].name
                return 0 if name.startswith("agent") else 1 if name.startswith("detector") else 2

            order = sorted(children, key=group)
            codes = []
            for g in (0, 1, 2):  # each group stops (and is waited for) before the next is told to
                codes += procs.stop([pe for pe in order if group(pe) == g], timeout=15.0)
            sub.undeclare()
            startup.close()
        print(f"stopped ({reason}): {printer.reports} reports, {printer.anomalous} with anomalies; "
              f"children exited {dict(zip([p.name for p, _ in order], codes, strict=True))}", file=out, flush=True)
    return 0 if reason in ("stopped", "duration") else 1


def check_detector_conf(conf: FleetConfig) -> None:
    """Backend name, preset and ``[detector.pipeline]`` settings, checked without loading any model
    (the store would otherwise find a typo only after simulating the clean run)."""
    from detector.features import backend_spec
    from detector.presets import resolve_conf

    backend_spec(conf.detector.backend)
    resolve_conf(conf.detector.preset, conf.detector.pipeline or None)


def busy_ports(conf: FleetConfig, monitor: bool = True) -> list[str]:
    """What is already listening on the router's TCP endpoints or the monitor's port, naming the holder."""
    from fleet import ports

    out = []
    for ep in conf.bus.listen:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.split("#")[0].rpartition(":")
        if proto in ("tcp", "tls") and port.isdigit():
            msg = ports.check_free(host.strip("[]"), int(port), f"bus.listen {ep}")
            if msg:
                out.append(msg)
    if monitor:
        msg = ports.check_free(conf.monitor.host, conf.monitor.port, "monitor.port")
        if msg:
            out.append(msg)
    return out


def _wait_ready(ready: Any, children: list, stop_event: Any, timeout: float, what: str,
                poll: Any = None) -> str:
    end = time.monotonic() + timeout
    while not ready.wait(0.2):
        if poll is not None:
            poll()
        if stop_event.is_set():
            return "stopped"
        for p, _ in children:
            if not p.is_alive():
                return f"{p.name} exited with code {p.exitcode} during start-up"
        if time.monotonic() > end:
            return f"{what} not ready after {timeout:.0f} s"
    if poll is not None:
        poll()
    return "ready"


def configure(parser: argparse.ArgumentParser) -> None:
    common.add_bus_arguments(parser)  # --listen: where the router listens; --connect: where the services join it
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--no-monitor", action="store_true", help="do not start the web monitor")
    parser.add_argument("--sim-site", default="demo", help="simulated site the robots patrol (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="simulated site's seed (default: %(default)s)")
    parser.add_argument("--detectors", type=int, default=1, metavar="N",
                        help="detector processes sharing the robots (default: %(default)s)")
    parser.add_argument("--no-robots", action="store_true",
                        help="no simulated robots: be the hub (router, store, detectors, monitor) that real "
                             "robots on other hosts connect to")


def run(args: argparse.Namespace) -> int:
    import msgspec

    from fleetwatch.procs import stop_on_signals

    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration {args.duration!r}: expected a positive number of seconds")
    from agents.sim import SITES

    if args.sim_site not in SITES:
        raise ConfigError(f"--sim-site {args.sim_site!r}: unknown simulated site (valid: {', '.join(sorted(SITES))})")
    conf = common.load_config(args)
    conf = msgspec.structs.replace(conf, bus=msgspec.structs.replace(
        conf.bus, listen=args.listen or conf.bus.listen, connect=args.connect or conf.bus.connect))
    with stop_on_signals() as stop:
        return main(conf, stop, duration=args.duration, monitor=not args.no_monitor, sim_site=args.sim_site,
                    seed=args.seed, robots=not args.no_robots, detectors=args.detectors)
