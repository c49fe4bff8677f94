"""Who holds a TCP port: so "address in use" can name the process to stop instead of leaving the user to guess.

Linux only (``/proc/net/tcp*`` → socket inode → ``/proc/<pid>/fd``); elsewhere, or when the holder belongs to
another user whose ``/proc`` entries we cannot read, the answer is None and the error just names the port.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
from pathlib import Path

_LISTEN = "0A"


def _listen_inodes(port: int) -> set[str]:
    inodes: set[str] = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 9 and f[3] == _LISTEN and int(f[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(f[9])
    return inodes


def holder(port: int) -> tuple[int, str] | None:
    """``(pid, command line)`` of a process listening on TCP ``port``, if one can be found."""
    inodes = _listen_inodes(port)
    if not inodes:
        return None
    links = {f"socket:[{i}]" for i in inodes}
    for pid_dir in Path("/proc").iterdir():
        if not pid_dir.name.isdigit():
            continue
        try:
            fds = list((pid_dir / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            with contextlib.suppress(OSError):
                if os.readlink(fd) in links:
                    cmd = (pid_dir / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
                    return int(pid_dir.name), cmd[:200]
    return None


def busy_message(port: int, what: str) -> str:
    """"port N (what) is in use by pid P (cmd)" — or without the pid when it cannot be found."""
    h = holder(port)
    who = f" by pid {h[0]} ({h[1]})" if h else ""
    return f"port {port} ({what}) is already in use{who}; stop that process or choose another port"


def check_free(host: str, port: int, what: str) -> str | None:
    """None when ``host:port`` can be bound now (TIME_WAIT leftovers do not count), else ``busy_message``."""
    if port == 0:
        return None
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                return busy_message(port, what)
            return None  # another problem (address not local...): the real bind reports it
    return None
