"""Self-calibration of the match threshold Δ per camera (the paper's method), and DBSCAN's eps.

For N pairs of consecutive, horizontally shifted frames, and each Δ in 0.0, 0.1, …, 0.9: keep the matches
above Δ, take the displacement length ``d = ‖kp_ref[i] − kp_query[j]‖`` of each, and score the pair with
``cv / mp`` — the coefficient of variation of the displacements (σ/μ: small when every match moves the
same way, as the true matches of a pure shift do) divided by the number of matches mp. The curve is the
mean score over the usable pairs; Δ* is its knee.

Shape of the curve and the knee's arguments: raising Δ removes wrong matches first (cv falls a little) and
then, past the matcher's sweet spot, the true ones (mp collapses), so ``cv / mp`` grows slowly and then
steeply — an *increasing, convex* curve (on synthetic pairs with many wrong matches at Δ = 0 it first
dips; the knee is sought from the curve's minimum to its maximum, see ``find_knee``).
``kneed.KneeLocator(curve="convex", direction="increasing")`` finds the point of maximum curvature where
the steep rise begins: the largest Δ before the match count collapses, i.e. as strict as possible while
keeping the matches. (On the 17 real TUM frames: SIFT Δ* = 0.6, ORB Δ* = 0.4.)

One ``match`` per pair at Δ = 0, thresholded for every Δ (the Matches contract): a sweep costs one
matching pass per pair.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import msgspec
import numpy as np

from detector.features import Backend, Features

log = logging.getLogger(__name__)

DELTAS = np.round(np.arange(0.0, 1.0, 0.1), 1)
"""The paper's sweep: Δ = 0.0 … 0.9 in steps of 0.1 (10 values)."""

MIN_MATCHES = 3  # a pair's score at one Δ needs this many matches (σ of fewer says nothing)
MIN_PAIRS = 2  # fewer usable pairs → fallback Δ


class CalibrationError(ValueError):
    """A calibration that cannot be computed or a calibration file that cannot be read."""


class Calibration(msgspec.Struct):
    """The result of self-calibration for one camera + backend, stored as JSON."""

    camera: str
    backend: str
    backend_settings: dict
    deltas: list[float]
    curve: list[float | None]  # mean cv/mp over usable pairs per Δ; None where no pair had ≥ 3 matches
    band_min: list[float | None]
    band_max: list[float | None]
    delta: float  # Δ*, the threshold to use
    n_pairs: int  # usable pairs
    fallback: str = ""  # why Δ is the backend's default instead of the knee (empty when the knee was found)
    version: int = 1


def default_delta(backend: Backend | str) -> float:
    """The backend's documented default threshold, used when calibration cannot find a knee."""
    from detector.features import BACKENDS

    name = backend.name if isinstance(backend, Backend) else backend
    if name not in BACKENDS:
        raise CalibrationError(f"unknown backend {name!r} (valid: {', '.join(BACKENDS)})")
    return BACKENDS[name].default_delta


def pair_scores(ref: Features, query: Features, matches, deltas: np.ndarray = DELTAS) -> np.ndarray:
    """``cv / mp`` of one pair for each Δ (NaN where fewer than ``MIN_MATCHES`` matches survive)."""
    out = np.full(len(deltas), np.nan)
    for k, d in enumerate(deltas):
        m = matches.above(float(d))
        if len(m) < MIN_MATCHES:
            continue
        dist = np.linalg.norm(ref.keypoints[m.ref] - query.keypoints[m.query], axis=1).astype(np.float64)
        mu = dist.mean()
        if mu <= 1e-9:
            continue  # no displacement: not a shifted pair
        out[k] = (dist.std() / mu) / len(m)
    return out


def find_knee(deltas: Sequence[float], curve: Sequence[float]) -> float | None:
    """The Δ where the increasing convex curve bends (kneed), or None when it has no knee."""
    from kneed import KneeLocator

    x = np.asarray(deltas, float)
    y = np.asarray(curve, float)
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(x) < 3:
        return None
    # The knee is sought on the rising part, from the minimum to the maximum: before its minimum the curve
    # can fall (wrong matches go first and cv drops faster than mp), and past its maximum it is made of a
    # handful of matches whose cv says nothing.
    low = int(np.argmin(y))
    top = low + int(np.argmax(y[low:]))
    x, y = x[low : top + 1], y[low : top + 1]
    if len(x) < 3 or y[-1] - y[0] <= 1e-9 * max(abs(float(y[-1])), 1e-30):
        return None  # not increasing: no bend to find
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # kneed warns "no knee/elbow found"; we report it ourselves
        knee = KneeLocator(x, y, curve="convex", direction="increasing").knee
    return None if knee is None else float(np.round(knee, 3))


def calibrate(
    backend: Backend,
    pairs: Iterable[tuple[np.ndarray | Features, np.ndarray | Features]],
    camera: str,
    deltas: np.ndarray = DELTAS,
    progress: bool = False,
    total: int | None = None,
) -> Calibration:
    """Self-calibrate Δ for ``camera`` from shifted pairs (images or precomputed ``Features``).

    Fallback (recorded in ``Calibration.fallback``, with a warning): fewer than 2 usable pairs, or a
    curve with no knee (flat / not convex) → the backend's default Δ (``default_delta``).
    """
    rows = []
    it = pairs
    if progress:
        from tqdm import tqdm

        it = tqdm(pairs, total=total, desc=f"calibrate {camera}", unit="pair")
    n_seen = 0
    for a, b in it:
        n_seen += 1
        fa = a if isinstance(a, Features) else backend.extract(a)
        fb = b if isinstance(b, Features) else backend.extract(b)
        matches = backend.match(fa, fb)
        s = pair_scores(fa, fb, matches, deltas)
        if np.isfinite(s).sum() < 2:
            log.info("pair %d unusable: %d matches at Δ=0", n_seen, len(matches))
            continue
        rows.append(s)
    if n_seen == 0:
        raise CalibrationError("no frame pairs given")
    fallback = ""
    if len(rows) < MIN_PAIRS:
        fallback = f"only {len(rows)} usable pair(s) of {n_seen} (need {MIN_PAIRS})"
        arr = np.array(rows).reshape(-1, len(deltas)) if rows else np.full((1, len(deltas)), np.nan)
    else:
        arr = np.array(rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
        curve = np.nanmean(arr, axis=0)
        lo = np.nanmin(arr, axis=0)
        hi = np.nanmax(arr, axis=0)
    delta = None
    if not fallback:
        delta = find_knee(deltas, curve)
        if delta is None:
            fallback = "the score curve has no knee (flat or not convex)"
    if fallback:
        delta = default_delta(backend)
        warnings.warn(f"calibration of {camera!r}: {fallback}; using {backend.name}'s default Δ={delta}",
                      stacklevel=2)
        log.warning("calibration of %r: %s; using default Δ=%s", camera, fallback, delta)

    def lst(v: np.ndarray) -> list[float | None]:
        return [None if not np.isfinite(x) else float(x) for x in v]

    return Calibration(
        camera=camera,
        backend=backend.name,
        backend_settings=backend.settings(),
        deltas=[float(d) for d in deltas],
        curve=lst(curve),
        band_min=lst(lo),
        band_max=lst(hi),
        delta=float(delta),
        n_pairs=len(rows),
        fallback=fallback,
    )


def save_calibration(cal: Calibration, path: str | Path) -> None:
    Path(path).write_bytes(msgspec.json.format(msgspec.json.encode(cal), indent=2))


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file; a missing, unreadable or malformed file raises ``CalibrationError``."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise CalibrationError(f"cannot read calibration file {p}: {e.strerror or e}") from e
    try:
        cal = msgspec.json.decode(data, type=Calibration)
    except msgspec.DecodeError as e:
        raise CalibrationError(f"calibration file {p} is not a valid calibration: {e}") from e
    if not 0.0 <= cal.delta < 1.0:
        raise CalibrationError(f"calibration file {p}: delta {cal.delta} is outside [0, 1)")
    return cal


def plot_calibration(cal: Calibration, path: str | Path) -> None:
    """The paper's figure: mean cv/mp over Δ, the min/max band over pairs, and the knee Δ*."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.array(cal.deltas)

    def arr(v: list[float | None]) -> np.ndarray:
        return np.array([np.nan if a is None else a for a in v], float)

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.fill_between(x, arr(cal.band_min), arr(cal.band_max), alpha=0.25, label="min–max over pairs")
    ax.plot(x, arr(cal.curve), "o-", label=f"mean over {cal.n_pairs} pairs")
    label = f"Δ* = {cal.delta:.2f}" + (" (fallback)" if cal.fallback else " (knee)")
    ax.axvline(cal.delta, color="r", ls="--", label=label)
    ax.set_xlabel("match threshold Δ")
    ax.set_ylabel("cv / mp")
    ax.set_yscale("log")
    ax.set_title(f"self-calibration: {cal.camera} / {cal.backend}")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def dbscan_eps(points: np.ndarray, k: int = 5, fallback: float = 30.0) -> float:
    """DBSCAN eps from the knee of the sorted k-distance curve (distance to each point's k-th neighbour).

    The sorted k-distances rise slowly inside clusters and steeply for noise points: increasing convex,
    so the knee is where noise begins. Fewer than k + 2 points or no knee → ``fallback`` (px).
    kneed's ``online`` mode: offline it picks the most prominent knee, which on a curve with a long noise
    tail lies inside the tail (eps ≈ 150 px for clusters spaced 5 px); online it keeps the first bend.
    """
    from kneed import KneeLocator
    from sklearn.neighbors import NearestNeighbors

    pts = np.asarray(points, float).reshape(-1, 2)
    if len(pts) < k + 2:
        return float(fallback)
    dist, _ = NearestNeighbors(n_neighbors=k + 1).fit(pts).kneighbors(pts)
    kd = np.sort(dist[:, k])
    if np.ptp(kd) <= 1e-9:
        return float(fallback)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        knee = KneeLocator(np.arange(len(kd)), kd, curve="convex", direction="increasing", online=True).knee
    if knee is None or kd[int(knee)] <= 0:
        return float(fallback)
    return float(kd[int(knee)])
