"""Child processes and graceful shutdown: the one helper every fleet executable uses.

Why a helper: a Zenoh session must never be forked (a forked child hangs in ``zenoh.open``), so every child
starts with the ``spawn`` method; and a service must stop on Ctrl-C / SIGTERM by leaving its ``with``
blocks (sessions closed, tokens undeclared) rather than dying mid-put. Each child gets a shared stop event.

Signals: a signal handler must never take a lock — ``mp.Event.set`` (or ``threading.Event.set``) in a
handler deadlocks when the signal lands while the same thread holds the event's lock (the issue saw 0 of 5
children exit). So the handler only writes one byte to a pipe (async-signal-safe, no lock), and a watcher
thread sets the event. A second signal while stopping exits at once; a child still alive ``grace_s`` after
the first is ended with ``os._exit``.

Children and their parent: a child runs in its own process group (Ctrl-C in the terminal reaches only the
parent, which stops the children in order: agents, detectors, then the rest), yet exits on SIGTERM or
SIGINT sent to it directly. It dies with its parent: on Linux ``prctl(PR_SET_PDEATHSIG, SIGTERM)``, and on
every system a watch on multiprocessing's parent sentinel (a pipe the parent holds open; it becomes readable
when the parent dies, even by ``kill -9``). ``PR_SET_PDEATHSIG`` fires when the *thread* that started the
child ends, so start children from a thread that lives as long as they should (the main thread).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from fleet.lifecycle import set_parent_death_signal

log = logging.getLogger(__name__)

SPAWN = mp.get_context("spawn")
GRACE_S = 30.0  # after a stop signal, a child that has not finished is ended this much later


class _SignalPipe:
    """SIGINT/SIGTERM → one byte on a pipe (no lock in the handler); a daemon thread calls ``on_signal``."""

    def __init__(self, on_signal: Callable[[int], None], extra_fds: Sequence[int] = (),
                 on_extra: Callable[[], None] | None = None) -> None:
        self.r, self.w = os.pipe()
        os.set_blocking(self.w, False)
        self.count = 0  # signals seen (written by the handler: a plain int, no lock)
        self.on_signal, self.extra, self.on_extra = on_signal, list(extra_fds), on_extra
        self.thread = threading.Thread(target=self._watch, name="signal-watch", daemon=True)
        self.thread.start()

    def handler(self, signum: int, _frame: Any) -> None:
        self.count += 1
        with contextlib.suppress(OSError):  # pipe full: a byte is already waiting
            os.write(self.w, bytes([signum]))

    def _watch(self) -> None:
        fds = [self.r, *self.extra]
        while True:
            ready = mp.connection.wait(fds)
            if self.r in ready:
                try:
                    data = os.read(self.r, 64)
                except OSError:
                    return
                if not data:
                    return
                for signum in data:
                    self.on_signal(signum)
            for fd in self.extra:
                if fd in ready:
                    fds.remove(fd)
                    if self.on_extra is not None:
                        self.on_extra()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.w)


def _child_entry(target: Callable[..., Any], args: tuple, kwargs: dict, stop_event: Any,
                 log_level: int, parent_pid: int | None = None, grace_s: float = GRACE_S) -> None:
    """Runs in the spawned child: SIGTERM/SIGINT/parent death → stop event (set by a thread, not a handler)."""
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")
    name = mp.current_process().name
    with contextlib.suppress(OSError):
        os.setpgid(0, 0)  # own group: the terminal's Ctrl-C goes to the parent, which stops us in order
    stopping = threading.Event()

    def begin_stop(why: str) -> None:
        if stopping.is_set():
            log.warning("%s: %s again while stopping; exiting now", name, why)
            os._exit(128 + signal.SIGTERM)
        stopping.set()
        log.info("%s: %s; stopping", name, why)
        stop_event.set()

        def deadline() -> None:
            time.sleep(grace_s)
            log.error("%s: still running %.0f s after %s; exiting", name, grace_s, why)
            os._exit(1)

        threading.Thread(target=deadline, name="stop-deadline", daemon=True).start()

    parent = mp.parent_process()
    sentinels = [parent.sentinel] if parent is not None and parent.sentinel is not None else []
    pipe = _SignalPipe(lambda s: begin_stop(f"signal {signal.Signals(s).name}"), sentinels,
                       lambda: begin_stop("parent process died"))
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, pipe.handler)
    set_parent_death_signal(signal.SIGTERM)
    if parent_pid is not None and os.getppid() != parent_pid:  # it died before prctl took effect
        begin_stop("parent process died before start-up")
    try:
        target(*args, stop_event=stop_event, **kwargs)
    except Exception as e:
        if not clear_error(e):
            raise
        log.error("%s: %s", name, e)  # the message says it all (file, key, offset): no traceback
        sys.exit(1)


# errors whose message names the problem (a file and offset, a config key, a port): logged without a traceback
_CLEAR_ERRORS = (("fleet.conf", "ConfigError"), ("fleet.bus", "BusError"), ("fleet.source", "SourceError"),
                 ("store.serve", "StoreError"), ("store.mcap_io", "McapFormatError"),
                 ("monitor.server", "MonitorError"), ("monitor.db", "DatabaseError"))


def clear_error(e: BaseException) -> bool:
    """True for fleetwatch's own input errors (their message is the diagnosis); only already-imported
    modules are looked at — an error of a module never imported cannot have been raised."""
    for module, name in _CLEAR_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if isinstance(cls, type) and isinstance(e, cls):
            return True
    return False


def spawn(target: Callable[..., Any], *args: Any, name: str, stop_event: Any = None,
          **kwargs: Any) -> tuple[mp.Process, Any]:
    """Start ``target(*args, stop_event=ev, **kwargs)`` in a ``spawn`` child; returns (process, ev).

    ``target`` must be importable (a module-level function) and its arguments picklable.
    """
    ev = stop_event if stop_event is not None else SPAWN.Event()
    p = SPAWN.Process(target=_child_entry, name=name,
                      args=(target, args, kwargs, ev, logging.getLogger().getEffectiveLevel(), os.getpid()),
                      daemon=False)
    p.start()
    log.info("started %s (pid %s)", name, p.pid)
    return p, ev


def stop(procs: Sequence[tuple[mp.Process, Any]], timeout: float = 5.0) -> list[int | None]:
    """Stop children gracefully: set their stop events, wait, then SIGTERM, then SIGKILL; return exit codes."""
    for _, ev in procs:
        if ev is not None:
            ev.set()
    deadline = time.monotonic() + timeout
    for p, _ in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p, _ in procs:
        if p.is_alive():
            log.warning("%s did not stop in %.1f s; terminating", p.name, timeout)
            p.terminate()
            p.join(2.0)
        if p.is_alive():
            log.warning("%s ignored SIGTERM; killing", p.name)
            p.kill()
            p.join(2.0)
    return [p.exitcode for p, _ in procs]


@contextlib.contextmanager
def stop_on_signals(stop_event: threading.Event | None = None) -> Iterator[threading.Event]:
    """Within the block, SIGINT and SIGTERM set ``stop_event`` instead of raising; handlers restored after.

    Only in the main thread (signal handlers cannot be installed elsewhere); in other threads the event is
    simply yielded.
    """
    ev = stop_event if stop_event is not None else threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield ev
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum: int) -> None:  # runs in the watcher thread, not in the handler
        log.info("signal %s: stopping", signal.Signals(signum).name)
        ev.set()

    pipe = _SignalPipe(on_signal)
    for s in old:
        signal.signal(s, pipe.handler)
    try:
        yield ev
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        pipe.close()


def wait(stop_event: Any, duration: float | None = None, poll: float = 0.2,
         alive: Sequence[mp.Process] = ()) -> str:
    """Block until the stop event, the duration, or a child's unexpected exit; returns which one."""
    end = None if duration is None else time.monotonic() + duration
    while True:
        if stop_event.is_set():
            return "stopped"
        if end is not None and time.monotonic() >= end:
            return "duration"
        for p in alive:
            if not p.is_alive():
                return f"{p.name} exited with code {p.exitcode}"
        stop_event.wait(poll)
