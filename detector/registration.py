"""Registration that tolerates parallax: a global homography, then a local correction per 8-px cell.

Why: one homography registers one plane. On a real robot revisit the table, the floor and the sofa lie at
different depths, so everything off the dominant plane is misregistered and lights up along its depth edges
(the first default preset: 4 false regions per frame on real revisits, 5 per pair on the TUM office frames).

How (``register``):
1. **Global model.** A MAGSAC homography H fitted to the matches above Δ (the self-calibrated threshold
   still decides which matches are reliable enough to fit geometry).
2. **Static matches at any depth.** Every mutual candidate (any confidence) that is consistent with the
   epipolar geometry of the pair (a MAGSAC fundamental matrix fitted to the matches above Δ) or with H.
   A point on a nearer or farther surface does not follow H but does follow F, so it is *matched*, not
   evidence of change. The paper's "unmatched keypoints" are what is left: points with no static match.
3. **Local correction.** For every cell of the query's 1/8-resolution grid, the hypotheses for its
   counterpart in the reference are H⁻¹ of the cell and H⁻¹ corrected by the residual (ref − H⁻¹(query))
   of each of the ``k`` nearest static matches (within ``radius`` px). The hypothesis whose reference
   descriptor (the backend's dense map, e.g. XFeat's) agrees best with the query cell is kept, and the
   offsets are median-filtered over 5×5 cells (an object a few cells wide has no counterpart of its own
   to choose, so it takes its surroundings' offset). A surface at another depth takes the residual of the matches
   on it; a **new object cannot be explained away**: it has no matches of its own, every hypothesis its
   cells get comes from the background around it, and the background is not what the query shows there.

Measured side by side in BENCHMARKS.md ("Detection on real imagery", ``benchmarks/real_benchmark.py``
with ``--conf``): the correction off (``k = 0``: H alone) against on. Tried during development and not
kept: hypotheses along each cell's epipolar line (fewer false regions on the TUM parallax pairs, but new
objects explained away: dev-set recall fell), and dense optical flow (OpenCV DIS, forward–
backward checked) as a residual alignment (unconstrained displacements on low-texture floors and walls,
no gain).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from detector.features import Features, Matches

CELL = 8  # px per cell of the dense descriptor grid


@dataclass
class DenseMap:
    """A backend's dense descriptor map: ``feats`` float32 [C x h x w], L2-normalised per cell, for an image
    of ``size`` (w, h) px (cell (j, i) covers px [8i, 8i+8) × [8j, 8j+8) of that image)."""

    feats: np.ndarray
    size: tuple[int, int]


class CellEvidence:
    """The learned change cue per query cell: 1 − the best cosine between the query cell's dense descriptor
    and the reference's at the cell's registered position (±half a cell), 0 where the cell's H⁻¹ falls
    outside the reference. Indexed like an [h x w] array (``ev[r0:r1, c0:c1]``, ``np.asarray(ev)``).

    Computed per cell on first use and kept: only the cells of the proposals that reach the descriptor cue
    are ever read, a few hundred of 4800, and the whole map cost two fifths of the registration (one bilinear
    sample of the reference's map per cell and offset). A cell's value does not depend on which others
    were asked for (``tests/test_regions.py``)."""

    JITTER = np.array([(dx, dy) for dy in (-CELL / 2, 0, CELL / 2) for dx in (-CELL / 2, 0, CELL / 2)])

    def __init__(self, q_feats: np.ndarray, r_dense: DenseMap, at: np.ndarray, rs: np.ndarray,
                 valid: np.ndarray) -> None:
        self._q = q_feats  # [C x N] the query cells' descriptors
        self._r, self._at, self._rs = r_dense, at, rs  # reference map, registered positions [N x 2] (ref px)
        self._values = np.zeros(valid.shape, np.float32)
        self._done = ~valid  # invalid cells read 0 without being computed
        self.shape = valid.shape

    def _fill(self, rows: slice, cols: slice) -> None:
        todo = np.zeros(self.shape, bool)
        todo[rows, cols] = ~self._done[rows, cols]
        n = np.flatnonzero(todo)
        if not len(n):
            return
        desc, inside = sample_dense(self._r, (self._at[n, None, :] + self.JITTER[None]) * self._rs)
        sim = np.einsum("cn,cnk->nk", self._q[:, n], desc)
        sim[~inside] = -1.0
        self._values.flat[n] = (1.0 - sim.max(1)).astype(np.float32)
        self._done.flat[n] = True

    def __getitem__(self, key: tuple[slice, slice]) -> np.ndarray:
        rows, cols = key
        self._fill(rows, cols)
        return self._values[rows, cols]

    def __array__(self, dtype: object = None, copy: object = None) -> np.ndarray:
        self._fill(slice(None), slice(None))
        return np.array(self._values, dtype=dtype)  # a copy: the cache stays as computed


@dataclass
class Registration:
    """Query ↔ reference geometry, query pixels unless said otherwise."""

    homography: np.ndarray  # 3×3 reference → query
    static: Matches  # mutual candidates consistent with F or H: the scene that is still there
    cell_offsets: np.ndarray  # [h x w x 2] correction (reference px) added to H⁻¹(cell centre)
    cell_evidence: CellEvidence | None  # [h x w] descriptor change at the registered position (None: no map)
    cell_valid: np.ndarray  # [h x w] bool: the cell's H⁻¹ lies inside the reference

    def mapping(self, scale: float, query_size: tuple[int, int]) -> np.ndarray:
        """float32 [H' x W' x 2]: for each pixel of the query at ``scale``, its counterpart in the reference
        at ``scale`` (for ``cv2.remap``): H⁻¹ plus the cells' offsets, interpolated bilinearly."""
        qw, qh = query_size
        ws, hs = max(8, round(qw * scale)), max(8, round(qh * scale))
        off = cv2.resize(self.cell_offsets.astype(np.float32), (ws, hs), interpolation=cv2.INTER_LINEAR)
        ys, xs = np.mgrid[0:hs, 0:ws].astype(np.float64)
        full = np.stack([(xs + 0.5) * qw / ws - 0.5, (ys + 0.5) * qh / hs - 0.5], -1)
        ref = cv2.perspectiveTransform(full.reshape(-1, 1, 2), np.linalg.inv(self.homography)).reshape(hs, ws, 2)
        ref += off
        return ((ref + 0.5) * np.array([ws / qw, hs / qh]) - 0.5).astype(np.float32)


def cell_centres(size: tuple[int, int]) -> np.ndarray:
    """float64 [h x w x 2] pixel centres of the cells of an image of ``size`` (w, h)."""
    w, h = size
    ys, xs = np.mgrid[0 : h // CELL, 0 : w // CELL].astype(np.float64)
    return np.stack([xs * CELL + (CELL - 1) / 2, ys * CELL + (CELL - 1) / 2], -1)


def sample_dense(dense: DenseMap, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of ``dense`` at pixel points ``pts`` [..., 2] → (unit descriptors [C, ...], inside)."""
    import torch
    import torch.nn.functional as F

    w, h = dense.size
    gx = (pts[..., 0] + 0.5) / w * 2 - 1
    gy = (pts[..., 1] + 0.5) / h * 2 - 1
    shape = gx.shape
    grid = np.stack([gx.reshape(1, -1), gy.reshape(1, -1)], -1)[None].astype(np.float32)
    with torch.inference_mode():
        out = F.grid_sample(torch.from_numpy(dense.feats)[None], torch.from_numpy(grid), align_corners=False,
                            mode="bilinear")[0, :, 0].numpy()
    # what torch.nn.functional.normalize(out, dim=0) computes (x / max(|x|, 1e-12), the norm summed over C in
    # order): on one core torch's strided norm over C cost 21 ms a call, NumPy's 6 (benchmarks/bench_exact.py)
    norm = np.sqrt(np.einsum("cn,cn->n", out, out))
    out /= np.maximum(norm, np.float32(1e-12))
    inside = (np.abs(gx) < 1) & (np.abs(gy) < 1)
    return out.reshape((dense.feats.shape[0], *shape)), inside


def static_matches(rf: Features, qf: Features, all_matches: Matches, fit: Matches, hmat: np.ndarray,
                   px: float) -> tuple[Matches, np.ndarray | None, np.ndarray]:
    """Mutual candidates consistent with the pair's epipolar geometry (F from ``fit``) or with H, the
    fundamental matrix (None when it could not be fitted), and which of the static matches follow H."""
    if len(all_matches) == 0:
        return all_matches, None, np.zeros(0, bool)
    r = rf.keypoints[all_matches.ref].astype(np.float64)
    q = qf.keypoints[all_matches.query].astype(np.float64)
    proj = cv2.perspectiveTransform(r.reshape(-1, 1, 2), hmat).reshape(-1, 2)
    on_plane = np.linalg.norm(proj - q, axis=1) < px
    ok = on_plane.copy()
    fmat = None
    if len(fit) >= 8:
        fr = rf.keypoints[fit.ref].astype(np.float64)
        fq = qf.keypoints[fit.query].astype(np.float64)
        try:
            fm, inl = cv2.findFundamentalMat(fr, fq, cv2.USAC_MAGSAC, px, 0.999, 2000)
        except cv2.error:
            fm = None
        if fm is not None and fm.shape == (3, 3) and np.all(np.isfinite(fm)):
            fmat = fm
            lines = (fm @ np.c_[r, np.ones(len(r))].T).T  # epipolar lines in the query
            d = np.abs((lines * np.c_[q, np.ones(len(q))]).sum(1)) / np.maximum(np.hypot(lines[:, 0], lines[:, 1]),
                                                                             1e-12)
            ok |= d < px
    return all_matches.subset(ok), fmat, on_plane[ok]


def query_cells(rf: Features, qf: Features, grid: tuple[int, int] | None, h_inv: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The query's cells on a dense map of ``grid`` (w, h) px (None: the image cropped to whole cells): their
    centres in query px [N, 2], H⁻¹ of them in the reference [N, 2], and which lie inside it [h x w]."""
    qw, qh = qf.image_size
    grid = grid or (qw // CELL * CELL, qh // CELL * CELL)
    cc = cell_centres(grid)
    flat = cc.reshape(-1, 2) / np.array([grid[0] / qw, grid[1] / qh])  # grid px → query px
    base = cv2.perspectiveTransform(flat.reshape(-1, 1, 2), h_inv).reshape(-1, 2)
    rw, rh = rf.image_size
    valid = ((base[:, 0] >= 0) & (base[:, 0] < rw) & (base[:, 1] >= 0) & (base[:, 1] < rh)).reshape(cc.shape[:2])
    return flat, base, valid


def hypotheses(rf: Features, qf: Features, static: Matches, h_inv: np.ndarray, flat: np.ndarray, base: np.ndarray,
               k: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Each cell's counterparts to try in the reference ([N, K+1, 2] px): H⁻¹ of the cell (``base``) and H⁻¹
    corrected by the residual of each of its ``k`` nearest static matches; and which are not H⁻¹ repeated
    ([N, K+1] bool: a match beyond ``radius`` gives no correction)."""
    hyps, near = [base], [np.ones(len(flat), bool)]
    if len(static) and k > 0:
        from scipy.spatial import cKDTree

        qk = qf.keypoints[static.query].astype(np.float64)
        rk = rf.keypoints[static.ref].astype(np.float64)
        res = rk - cv2.perspectiveTransform(qk.reshape(-1, 1, 2), h_inv).reshape(-1, 2)
        kk = min(k, len(qk))
        dist, idx = cKDTree(qk).query(flat, k=kk)
        dist, idx = dist.reshape(len(flat), kk), idx.reshape(len(flat), kk)
        for j in range(kk):
            o = res[idx[:, j]].copy()
            near.append(dist[:, j] <= radius)
            o[~near[-1]] = 0.0
            hyps.append(base + o)
    return np.stack(hyps, 1), np.stack(near, 1)


def smoothed(chosen: np.ndarray, grid: tuple[int, int], smooth: int) -> np.ndarray:
    """The chosen offsets [N, 2] as an [h x w x 2] field, median-filtered over ``smooth`` × ``smooth`` cells.

    The offset field is piecewise smooth: a cell takes the median of its neighbourhood's choices, so an
    object a few cells wide gets its surroundings' offset (it has no counterpart of its own to choose) and a
    lone cell whose best hypothesis landed on a look-alike falls back in line."""
    offsets = chosen.reshape(*grid, 2).astype(np.float32)
    if smooth > 1:  # OpenCV's float median takes 3 or 5
        offsets = np.stack([cv2.medianBlur(np.ascontiguousarray(offsets[..., i]), int(smooth)) for i in range(2)], -1)
    return offsets


def register(rf: Features, qf: Features, static: Matches, hmat: np.ndarray, q_dense: DenseMap | None,
             r_dense: DenseMap | None, k: int = 8, radius: float = 96.0, smooth: int = 5) -> Registration:
    """Per-cell corrections of H from the ``static`` matches (``static_matches``); see the module docstring."""
    h_inv = np.linalg.inv(hmat)
    flat, base, valid = query_cells(rf, qf, q_dense.size if q_dense is not None else None, h_inv)
    gh, gw = valid.shape
    rw, rh = rf.image_size
    offsets = np.zeros((gh, gw, 2), np.float32)
    if q_dense is None or r_dense is None:
        return Registration(hmat, static, offsets, None, valid)
    cand, near = hypotheses(rf, qf, static, h_inv, flat, base, k, radius)
    rs = np.array([r_dense.size[0] / rw, r_dense.size[1] / rh])
    q_feats = q_dense.feats.reshape(q_dense.feats.shape[0], -1)
    # A match beyond ``radius`` gives the cell H⁻¹ itself, already hypothesis 0: only the others are sampled,
    # and the repeats score -1 — argmax keeps the first of equal scores, so the choice is the same.
    cell, hyp = np.nonzero(near)
    desc, inside = sample_dense(r_dense, cand[cell, hyp] * rs)  # [C, M]
    sim = np.full(cand.shape[:2], -1.0, np.float32)  # [N, K+1]
    sim[cell, hyp] = np.where(inside, np.einsum("cm,cm->m", q_feats[:, cell], desc), np.float32(-1.0))
    offsets = smoothed(cand[np.arange(len(flat)), sim.argmax(1)] - base, (gh, gw), smooth)
    # descriptor evidence at the registered position (±half a cell), not the best of all hypotheses
    evidence = CellEvidence(q_feats, r_dense, base + offsets.reshape(-1, 2), rs, valid)
    return Registration(hmat, static, offsets, evidence, valid)

