"""What every long-running part is stopped and started with: a ``threading.Event`` in a thread, a
``multiprocessing`` event in a spawned child — the same three methods, so one ``Protocol``."""

from __future__ import annotations

from typing import Protocol


class Event(Protocol):
    def is_set(self) -> bool: ...

    def set(self) -> None: ...

    def wait(self, timeout: float | None = None) -> bool: ...
