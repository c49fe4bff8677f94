"""Who may change an incident's state: operator accounts (hashed, from a file) or a one-time local token.

Why: the page's ack / dismiss / reopen were open to anyone who could reach the port, with whatever operator
name the caller wrote (issue 11). Now a state change needs a session, made by logging in, and the operator
recorded is the session's. Reading the page stays open to every allowed ``Host`` (the monitor shows, it
does not act on the fleet).

Two modes:

- **accounts** (``[monitor] accounts = "operators.txt"``): one ``name:scrypt$n$r$p$salt$hash`` line per
  operator (``hashlib.scrypt``, a random 16-byte salt per password; ``fleetwatch monitor --add-operator
  NAME`` writes them). Nothing readable from the file logs anyone in.
- **token** (no accounts file, loopback only): a random token made at each start and printed with the
  page's URL (``http://127.0.0.1:8765/#token=…``, the fragment never reaches a server log); whoever opens
  that link — or pastes the token — logs in under the name they give. That keeps ``fleetwatch up`` a
  zero-configuration demo while a page in another browser tab or site cannot act.

Sessions live in memory (a restart logs everyone out; the database keeps what they did), are bounded in
number, expire, and carry a CSRF token the page must echo in ``X-CSRF-Token``.
"""

from __future__ import annotations

import base64
import collections
import hashlib
import hmac
import logging
import os
import re
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from fleet.conf import ConfigError

log = logging.getLogger(__name__)

NAME = re.compile(r"^[A-Za-z0-9_.@\-]{1,60}$")
_SCRYPT = {"n": 2 ** 14, "r": 8, "p": 1}  # ~50 ms and 16 MB per check: slow for guessing, fine for logins
_MAXMEM = 64 * 1024 * 1024


def _b64(b: bytes) -> str:
    return base64.urlsafe_b64encode(b).decode().rstrip("=")


def _unb64(s: str) -> bytes:
    return base64.urlsafe_b64decode(s + "=" * (-len(s) % 4))


def hash_password(password: str, *, n: int = _SCRYPT["n"], r: int = _SCRYPT["r"], p: int = _SCRYPT["p"]) -> str:
    """``scrypt$n$r$p$salt$hash`` of ``password`` with a fresh random salt."""
    salt = os.urandom(16)
    h = hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, maxmem=_MAXMEM, dklen=32)
    return f"scrypt${n}${r}${p}${_b64(salt)}${_b64(h)}"


def verify_password(password: str, encoded: str) -> bool:
    """True when ``password`` matches ``encoded`` (constant-time comparison); False for a malformed hash."""
    try:
        scheme, n, r, p, salt, want = encoded.split("$")
        if scheme != "scrypt":
            return False
        got = hashlib.scrypt(password.encode(), salt=_unb64(salt), n=int(n), r=int(r), p=int(p), maxmem=_MAXMEM,
                             dklen=len(_unb64(want)))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got, _unb64(want))


_DUMMY = hash_password("not a password")  # unknown names cost the same time as known ones


def read_accounts(path: str | Path) -> dict[str, str]:
    """``{name: hash}`` from an accounts file; a ``ConfigError`` names the file and line of a bad entry."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"monitor.accounts: cannot read {p} ({e.strerror}); create it with "
                          "`fleetwatch monitor --add-operator NAME`") from e
    out: dict[str, str] = {}
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, h = line.partition(":")
        if not sep or not NAME.match(name) or not h.startswith("scrypt$") or h.count("$") != 5:
            raise ConfigError(f"{p}:{i}: expected `name:scrypt$n$r$p$salt$hash` (made by "
                              "`fleetwatch monitor --add-operator NAME`)")
        out[name] = h
    if not out:
        raise ConfigError(f"monitor.accounts: {p} lists no operator; add one with "
                          "`fleetwatch monitor --add-operator NAME`")
    return out


def add_account(path: str | Path, name: str, password: str) -> None:
    """Add or replace operator ``name`` in the accounts file (created mode 0600)."""
    if not NAME.match(name):
        raise ConfigError(f"operator name {name!r}: use 1-60 letters, digits, _ . @ -")
    if len(password) < 8:
        raise ConfigError("the password must have at least 8 characters")
    p = Path(path)
    lines = p.read_text().splitlines() if p.exists() else ["# fleetwatch monitor operators: name:scrypt hash"]
    lines = [ln for ln in lines if ln.partition(":")[0].strip() != name] + [f"{name}:{hash_password(password)}"]
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(lines) + "\n")


@dataclass
class Session:
    operator: str
    csrf: str
    expires: float


class Auth:
    """Logins and sessions of one monitor process (thread-safe)."""

    def __init__(self, accounts: dict[str, str] | None, *, ttl_s: float = 12 * 3600, max_sessions: int = 1000,
                 max_failures_per_min: int = 20):
        self.accounts = accounts
        self.mode = "accounts" if accounts else "token"
        self.token = None if accounts else secrets.token_urlsafe(24)
        self.ttl_s = ttl_s
        self.max_sessions = max_sessions
        self.max_failures = max_failures_per_min
        self._sessions: collections.OrderedDict[str, Session] = collections.OrderedDict()
        self._failures: dict[str, collections.deque] = {}
        self._lock = threading.Lock()

    def throttled(self, client: str) -> bool:
        """Too many failed logins from ``client`` in the last minute (guessing is slowed to a crawl)."""
        with self._lock:
            q = self._failures.get(client)
            now = time.monotonic()
            while q and now - q[0] > 60:
                q.popleft()
            return bool(q) and len(q) >= self.max_failures

    def login(self, operator: str, secret: str, client: str = "") -> tuple[str, Session] | None:
        """A new session for a correct name + password (accounts) or name + token (token mode); else None."""
        ok = False
        if isinstance(operator, str) and isinstance(secret, str) and NAME.match(operator):
            if self.accounts is not None:
                ok = verify_password(secret, self.accounts.get(operator, _DUMMY)) and operator in self.accounts
            else:
                ok = hmac.compare_digest(secret.encode(), (self.token or "").encode())
        if not ok:
            with self._lock:
                self._failures.setdefault(client, collections.deque()).append(time.monotonic())
                if len(self._failures) > 10_000:
                    self._failures.clear()
            log.warning("failed operator login as %r from %s", operator if isinstance(operator, str) else "?", client)
            return None
        sid = secrets.token_urlsafe(32)
        s = Session(operator, secrets.token_urlsafe(24), time.time() + self.ttl_s)
        with self._lock:
            self._sessions[sid] = s
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        log.info("operator %s logged in from %s", operator, client)
        return sid, s

    def session(self, sid: str | None) -> Session | None:
        if not sid:
            return None
        with self._lock:
            s = self._sessions.get(sid)
            if s is not None and s.expires < time.time():
                del self._sessions[sid]
                s = None
            return s

    def logout(self, sid: str | None) -> None:
        with self._lock:
            self._sessions.pop(sid or "", None)
