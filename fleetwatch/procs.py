"""Child processes and graceful shutdown: the one helper every fleet executable uses.

Why a helper: a Zenoh session must never be forked (a forked child hangs in ``zenoh.open``), so every child
starts with the ``spawn`` method; and a service must stop on Ctrl-C / SIGTERM by leaving its ``with``
blocks (sessions closed, tokens undeclared) rather than dying mid-put. Each child gets a shared stop event;
``SIGTERM`` in the child sets it, ``SIGINT`` is left to the parent (Ctrl-C reaches the whole process group,
the parent then stops the children in order).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

log = logging.getLogger(__name__)

SPAWN = mp.get_context("spawn")


def _child_entry(target: Callable[..., Any], args: tuple, kwargs: dict, stop_event: Any,
                 log_level: int) -> None:
    """Runs in the spawned child: SIGTERM → stop event; Ctrl-C is the parent's to handle."""
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: stop_event.set())
    target(*args, stop_event=stop_event, **kwargs)


def spawn(target: Callable[..., Any], *args: Any, name: str, stop_event: Any = None,
          **kwargs: Any) -> tuple[mp.Process, Any]:
    """Start ``target(*args, stop_event=ev, **kwargs)`` in a ``spawn`` child; returns (process, ev).

    ``target`` must be importable (a module-level function) and its arguments picklable.
    """
    ev = stop_event if stop_event is not None else SPAWN.Event()
    p = SPAWN.Process(target=_child_entry, name=name,
                      args=(target, args, kwargs, ev, logging.getLogger().getEffectiveLevel()), daemon=False)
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

    def handler(signum: int, _frame: Any) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        ev.set()

    for s in old:
        signal.signal(s, handler)
    try:
        yield ev
    finally:
        for s, h in old.items():
            signal.signal(s, h)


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
