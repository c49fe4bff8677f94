"""Where and in which precision the learned backends run: ``device`` and ``bf16`` resolved once per process.

Why a module of its own: the right choice depends on the host, not on the machine the defaults were tuned
on. bfloat16 autocast made XFeat + LighterGlue 2.3–2.5× faster on a Xeon with AMX / AVX512-BF16 and 1.5×
*slower* on one without (NOTES.md, "Hosts differ"), and robot CPUs (ARM, most NUCs) have neither. So
``bf16 = "auto"`` reads the CPU's instruction-set flags (``/proc/cpuinfo``) and ``device = "auto"`` takes
CUDA when torch sees a GPU. Both answers are cached: they cannot change while the process runs.

The default backend (XFeat + LighterGlue) sets ``bf16 = false``: on the AMX host bfloat16 saved nothing per
frame (faster extraction, slower matching), and it made the matches, the self-calibrated Δ and the
regions depend on the host (BENCHMARKS.md, "fp32 on every host"). ALIKED and DISK keep ``"auto"``.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Any

from fleet.conf import ConfigError

log = logging.getLogger(__name__)

DEVICES = ("auto", "cpu", "cuda")
# x86 flags of CPUs with native bfloat16 matrix arithmetic (AMX tiles, or AVX-512 BF16 dot products)
X86_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
# aarch64 "Features" entry of cores with the BF16 extension (Armv8.6 BFDOT / BFMMLA)
ARM_BF16_FLAGS = frozenset({"bf16"})

# PyPI's Linux x86-64 torch wheel is the CUDA build (the default install takes the CPU-only one)
CUDA_INSTALL = (".venv/bin/pip install --force-reinstall torch==2.13.0 --index-url https://pypi.org/simple "
                "(README, \"GPU\")")


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """The instruction-set flags of the first CPU in ``cpuinfo`` (default: ``/proc/cpuinfo``; empty when
    it cannot be read, e.g. on macOS)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            return frozenset()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            return frozenset(value.split())
    return frozenset()


def cpu_has_bf16(flags: frozenset[str] | None = None) -> bool:
    """True when the CPU computes bfloat16 natively (bf16 autocast then pays; without it, it costs)."""
    f = cpu_flags() if flags is None else flags
    return bool(f & (X86_BF16_FLAGS | ARM_BF16_FLAGS))


@functools.lru_cache(maxsize=1)
def _host_bf16() -> bool:
    ok = cpu_has_bf16()
    log.info("CPU %s bfloat16 natively (%s): bf16 = \"auto\" resolves to %s", "computes" if ok else "lacks",
             ", ".join(sorted(cpu_flags() & (X86_BF16_FLAGS | ARM_BF16_FLAGS))) or "no amx_bf16 / avx512_bf16",
             ok)
    return ok


def resolve_bf16(setting: Any, device: str) -> bool:
    """``bf16`` setting (``"auto"``, true, false) → whether to autocast to bfloat16 on ``device``."""
    if isinstance(setting, bool):
        return setting
    if setting != "auto":
        raise ConfigError(f"bf16 = {setting!r} must be \"auto\", true or false")
    if device == "cuda":
        import torch

        return bool(torch.cuda.is_bf16_supported())
    return _host_bf16()


def cuda_available() -> bool:
    """``torch.cuda.is_available()``, False when torch is not installed (the classical backends need none)."""
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())


def resolve_device(setting: Any) -> str:
    """``device`` setting → ``"cpu"`` or ``"cuda"``. ``"auto"`` takes CUDA when torch sees a GPU;
    ``"cuda"`` without one is an error that says why and how to install a CUDA build of torch."""
    if setting not in DEVICES:
        raise ConfigError(f"device = {setting!r} must be one of {', '.join(repr(d) for d in DEVICES)}")
    if setting == "cpu":
        return "cpu"
    if cuda_available():
        return "cuda"
    if setting == "cuda":
        try:
            import torch

            build = f"torch {torch.__version__}" + (" (a CPU-only build)" if torch.version.cuda is None else
                                                     f" built for CUDA {torch.version.cuda}, but no GPU is visible")
        except ImportError:
            build = "torch is not installed"
        raise ConfigError(f"device = \"cuda\" but CUDA is not available here: {build}. Use device = \"auto\" or "
                          f"\"cpu\", or install a CUDA build: {CUDA_INSTALL}")
    return "cpu"
