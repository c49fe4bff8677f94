"""Dying with the parent: every process a fleet executable starts must end when it does, even when the
parent is killed with ``kill -9`` (which no handler sees). On Linux the kernel does it:
``prctl(PR_SET_PDEATHSIG, signum)``. It fires when the *thread* that started the child ends, so a
process started from a short-lived thread gets the signal when that thread finishes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_PR_SET_PDEATHSIG = 1


def set_parent_death_signal(signum: int) -> bool:
    """Linux: have the kernel send ``signum`` to this process when its parent dies; False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
