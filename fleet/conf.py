"""The one place where a component's ``default_conf`` meets the user's overrides."""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key, the value and what was expected."""


def merge_conf(default: Mapping[str, Any], user: Mapping[str, Any] | None, where: str) -> dict[str, Any]:
    """Return ``default`` updated with ``user``; unknown keys are an error listing the valid ones.

    Nested dicts merge recursively. ``where`` names the component in error messages
    (e.g. ``"backend 'sift'"``), so a typo in ``fleet.toml`` points at its section.
    """
    out = copy.deepcopy(dict(default))
    for key, value in (user or {}).items():
        if key not in out:
            valid = ", ".join(sorted(out))
            raise ConfigError(f"{where}: unknown setting {key!r} (valid: {valid})")
        if isinstance(out[key], dict) and isinstance(value, Mapping):
            out[key] = merge_conf(out[key], value, f"{where}.{key}")
        else:
            out[key] = value
    return out


def check_number(where: str, value: Any, *, integer: bool = False, minimum: float | None = None,
                 maximum: float | None = None, exclusive_min: bool = False) -> float | int:
    """``value`` if it is a finite number in range (an ``int`` when ``integer``), else a ``ConfigError``
    naming ``where``. Booleans and strings are not numbers (TOML ``"abc"`` or ``true`` are typos here)."""
    kind = "an integer" if integer else "a number"
    rng = ""
    if minimum is not None:
        rng += f" {'>' if exclusive_min else '≥'} {minimum:g}"
    if maximum is not None:
        rng += f"{',' if rng else ''} ≤ {maximum:g}"
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok:
        raise ConfigError(f"{where} = {value!r}; expected {kind}{rng}")
    if not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r}; expected a finite number{rng}")
    if minimum is not None and (value <= minimum if exclusive_min else value < minimum):
        raise ConfigError(f"{where} = {value!r}; expected {kind}{rng}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{where} = {value!r}; expected {kind}{rng}")
    return value
