"""The one place where a component's ``default_conf`` meets the user's overrides."""

from __future__ import annotations

import copy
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
