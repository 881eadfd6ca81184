"""Lifting: the foreground pixels of one detection become a pseudo point cloud in the site frame.

A pixel in the box is foreground when its metric depth lies clearly in front of the site's known
background there (background − depth > max(margin_abs, margin_rel · background)), and when it
belongs to the dominant depth mode inside the box: the contiguous run of well-populated bins of a
log-depth histogram around its peak. That drops both the background seen through or around the
object and the long tail of edge pixels smeared between object and background (the paper's
complaint about pseudo-LiDAR). The kept points are farthest-point sampled to N.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .camera import Camera
from .depth_map import MetricDepth
from .finite import box_floats, finite_rows

MAX_FPS_CANDIDATES = 4096
"""Foreground pixels beyond this are thinned to a regular pixel sub-grid before sampling (the paper's
LiDAR-style point reduction); FPS cost grows with candidates × N."""


@dataclass(frozen=True)
class LiftResult:
    """Pseudo points (n, 3) in the site frame with their pixels (n, 2) and planar depths (n,);
    ``mask`` (box rows, box cols) marks every foreground pixel of the box crop whose top-left
    pixel is ``origin`` (col, row); ``n_foreground`` counts them before sampling. Empty arrays
    and a ``reason`` when nothing could be lifted."""

    points: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    origin: tuple[int, int]
    n_foreground: int
    reason: str = ""

    @property
    def ok(self) -> bool:
        return len(self.points) > 0


def _empty(reason: str, mask=None, origin=(0, 0)) -> LiftResult:
    m = np.zeros((0, 0), dtype=bool) if mask is None else mask
    return LiftResult(np.empty((0, 3)), np.empty((0, 2)), np.empty(0), m, origin, 0, reason)


def farthest_point_sampling(points, n: int) -> np.ndarray:
    """Indices of ``n`` points chosen greedily, each the farthest from those already chosen,
    starting from the point farthest from the centroid (deterministic). All indices when there
    are no more than n points; non-finite points are never chosen."""
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    finite = finite_rows(P)
    n = int(n)
    if n <= 0 or finite.size == 0:
        return np.empty(0, dtype=np.intp)
    if finite.size <= n:
        return finite
    Q = np.ascontiguousarray(P[finite])
    c = Q.mean(axis=0)
    start = int(np.argmax((Q[:, 0] - c[0]) ** 2 + (Q[:, 1] - c[1]) ** 2 + (Q[:, 2] - c[2]) ** 2))
    return finite[_farthest_first(Q, start, n)]


@njit(cache=True, nogil=True)
def _farthest_first(q: np.ndarray, start: int, n: int) -> np.ndarray:
    """The greedy farthest-point order of the finite points q (N > n) from row ``start``, as one
    compiled loop: in numpy each of the n picks cost nine array calls over every candidate."""
    m = q.shape[0]
    chosen = np.empty(n, dtype=np.intp)
    chosen[0] = start
    d = np.empty(m)
    for j in range(m):
        dx, dy, dz = q[j, 0] - q[start, 0], q[j, 1] - q[start, 1], q[j, 2] - q[start, 2]
        d[j] = dx * dx + dy * dy + dz * dz
    for k in range(1, n):
        i, best = 0, d[0]
        for j in range(1, m):
            if d[j] > best:
                i, best = j, d[j]
        chosen[k] = i
        for j in range(m):
            dx, dy, dz = q[j, 0] - q[i, 0], q[j, 1] - q[i, 1], q[j, 2] - q[i, 2]
            t = dx * dx + dy * dy + dz * dz
            if t < d[j]:
                d[j] = t
    return chosen


MIN_OWN_FRACTION = 0.2


def nearer_to_object(depth: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Mask of the pixels whose depth lies nearer the object's own (median) depth than the site's
    known background depth at that pixel (sky: NaN background, always the object's).

    A car passing in front of a tower's foot has tower pixels in its box; the network reads them
    somewhere between the car and the tower, just "in front of the background" enough to pass the
    foreground margin, and lifted they smear the car 15-20 m towards the tower it is 12 m from.
    With the background known per pixel, each pixel goes to whichever of the two depths it is
    nearer; the object's median is taken on the pixels that pass the first split. Used for
    compact rigid classes only (``lift(split_background=True)``): on machines it cut real boom
    and arm pixels and made the unit read farther than the truth more often (tuning_quick,
    seed 8: unsafe share 5 % -> 11 %), the unsafe direction."""
    d = np.asarray(depth, float)
    b = np.asarray(background, float)
    sky = ~np.isfinite(b)
    own = np.ones(len(d), bool)
    for _ in range(2):
        if not own.any():
            break
        med = float(np.median(d[own]))
        with np.errstate(invalid="ignore"):
            own = sky | (np.abs(d - med) <= np.abs(d - b))
    return own


def dominant_mode(depth: np.ndarray, bin_rel: float = 0.02, keep_frac: float = 0.05,
                  gap_bins: int = 1) -> np.ndarray:
    """Mask of the depths (1-D, positive finite) in the dominant mode: log-depth bins of relative
    width ``bin_rel``, smoothed [1 2 1]; from the peak outwards while a bin holds at least
    ``keep_frac`` of the peak (gaps of up to ``gap_bins`` weak bins are bridged)."""
    d = np.ascontiguousarray(np.asarray(depth, dtype=float).reshape(-1))
    if d.size == 0:
        return np.zeros(0, dtype=bool)
    return _dominant_mode(d, math.log1p(bin_rel), float(keep_frac), int(gap_bins)).reshape(np.shape(depth))


@njit(cache=True, nogil=True)
def _dominant_mode(d, width, keep_frac, gap_bins):
    """``dominant_mode`` as one compiled pass (histogram, [1 2 1] smoothing, walk out from the
    peak): in numpy it was a dozen calls an object."""
    ld = np.log(d)
    lo = ld.min()
    k = np.floor((ld - lo) / width).astype(np.intp)
    counts = np.zeros(k.max() + 1)
    for b in k:
        counts[b] += 1.0
    n = counts.size
    smooth = np.empty(n)
    for i in range(n):
        left = counts[i - 1] if i > 0 else 0.0
        right = counts[i + 1] if i + 1 < n else 0.0
        smooth[i] = 0.25 * left + 0.5 * counts[i] + 0.25 * right
    peak = 0
    for i in range(1, n):
        if smooth[i] > smooth[peak]:
            peak = i
    limit = keep_frac * smooth[peak]
    ends = np.empty(2, dtype=np.intp)
    for side, step in enumerate((-1, 1)):
        i, last, weak = peak, peak, 0
        while 0 <= i + step < n:
            i += step
            if smooth[i] >= limit:
                last, weak = i, 0
            else:
                weak += 1
                if weak > gap_bins:
                    break
        ends[side] = last
    return (k >= ends[0]) & (k <= ends[1])


BASE_BAND_FRAC = 0.25
"""The bottom quarter of a box's rows (at least two) is where a machine's chassis is: its
foreground pixels there say which columns it stands in."""


def base_column(lifted: LiftResult, band_frac: float = BASE_BAND_FRAC) -> float:
    """The median image column of ``lifted``'s foreground pixels in the bottom band of its box:
    where a machine stands, which the box's centre is not when a boom or an arm reaches out to
    one side of it. NaN when fewer than three pixels lie there."""
    m = lifted.mask
    if m.ndim != 2 or m.shape[0] == 0:
        return math.nan
    band = max(2, int(round(band_frac * m.shape[0])))
    cols = np.nonzero(m[-band:])[1]
    if cols.size < 3:
        return math.nan
    return float(np.median(cols)) + lifted.origin[0]


def lift(box, metric_depth, camera: Camera, background=None, *, n_points: int = 512,
         margin_rel: float = 0.05, margin_abs: float = 0.3, bin_rel: float = 0.02,
         keep_frac: float = 0.05, split_background: bool = False) -> LiftResult:
    """Foreground pseudo points of the detection ``box`` (x1, y1, x2, y2; pixel centres inside
    it) from the frame's ``metric_depth`` (H, W; planar, m). ``background`` (H, W) is the site's
    background depth (NaN = sky: anything finite there is in front); without it only the depth
    mode separates object from background. ``metric_depth`` may be a ``MetricDepth``, which
    converts only the box's window. Never raises on bad input: empty result + reason."""
    d = MetricDepth.of(metric_depth)
    w, h = camera.size
    if d.shape != (h, w):
        return _empty(f"depth map {d.shape} does not match the camera's {(h, w)}")
    bg = None if background is None else np.asarray(background, dtype=float)
    if bg is not None and bg.shape != d.shape:
        return _empty(f"background depth {bg.shape} does not match the depth map {d.shape}")
    try:
        x1, y1, x2, y2 = box_floats(box)
    except (TypeError, ValueError):
        return _empty(f"box must be 4 numbers, got {box!r}")
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        return _empty("box has non-finite coordinates")
    c0, c1 = max(0, math.ceil(x1)), min(w - 1, math.floor(x2))
    r0, r1 = max(0, math.ceil(y1)), min(h - 1, math.floor(y2))
    if c1 < c0 or r1 < r0:
        return _empty("box holds no pixel centre inside the image")
    crop = d.window(r0, r1 + 1, c0, c1 + 1)
    b = bg[r0:r1 + 1, c0:c1 + 1] if bg is not None else crop
    rows, cols, z, n_depth = _foreground_mode(crop, b, bg is not None, float(margin_abs), float(margin_rel),
                                              math.log1p(bin_rel), float(keep_frac), 1)
    if n_depth == 0:
        return _empty("no finite depth inside the box", np.zeros(crop.shape, dtype=bool), (c0, r0))
    if rows.size == 0:
        return _empty("no pixel in the box is in front of the background", np.zeros(crop.shape, dtype=bool),
                      (c0, r0))
    if bg is not None and split_background:
        own = nearer_to_object(z, bg[r0:r1 + 1, c0:c1 + 1][rows, cols])
        if own.sum() >= max(3, MIN_OWN_FRACTION * len(z)):
            rows, cols, z = rows[own], cols[own], z[own]
    mask = np.zeros(crop.shape, dtype=bool)
    mask[rows, cols] = True
    uv = np.empty((len(z), 2))
    uv[:, 0], uv[:, 1] = cols + c0, rows + r0
    cand = np.arange(len(z))
    step = 1
    while len(cand) > MAX_FPS_CANDIDATES:
        step += 1
        cand = np.flatnonzero((rows % step == 0) & (cols % step == 0))
    pts = camera.unproject_pixels(cols[cand] + c0, rows[cand] + r0, z[cand])
    sel = farthest_point_sampling(pts, n_points)
    if len(sel) == len(z) and step == 1:       # every point kept, in order (sel is 0 .. n-1)
        return LiftResult(pts, uv, z, mask, (c0, r0), int(len(z)))
    pick = cand[sel]
    return LiftResult(pts[sel], uv[pick], z[pick], mask, (c0, r0), int(len(z)))


@njit(cache=True, nogil=True)
def _foreground(crop, background, use_background, margin_abs, margin_rel):
    """Rows and columns (row-major, as np.nonzero) of the crop's pixels with a finite positive
    depth that lie in front of ``background`` by the margin (any depth over sky, NaN), and how
    many had a finite positive depth at all (0: the box has none)."""
    h, w = crop.shape
    rows = np.empty(h * w, dtype=np.intp)
    cols = np.empty(h * w, dtype=np.intp)
    n, n_depth = 0, 0
    for r in range(h):
        for c in range(w):
            v = crop[r, c]
            if not (np.isfinite(v) and v > 0):
                continue
            n_depth += 1
            if use_background:
                bv = background[r, c]
                if np.isfinite(bv) and not (bv - v > max(margin_abs, margin_rel * bv)):
                    continue
            rows[n] = r
            cols[n] = c
            n += 1
    return rows[:n], cols[:n], n_depth


@njit(cache=True, nogil=True)
def _foreground_mode(crop, background, use_background, margin_abs, margin_rel, width, keep_frac, gap_bins):
    """``_foreground``'s pixels that are in the dominant mode of their depths (``dominant_mode``
    with bins of log-width ``width``): rows, columns, depths, and how many pixels had a finite
    positive depth. One compiled call where the steps between cost more than the steps."""
    rows, cols, n_depth = _foreground(crop, background, use_background, margin_abs, margin_rel)
    n = rows.shape[0]
    z = np.empty(n)
    for i in range(n):
        z[i] = crop[rows[i], cols[i]]
    if n == 0:
        return rows, cols, z, n_depth
    mode = _dominant_mode(z, width, keep_frac, gap_bins)
    m = 0
    for i in range(n):
        if mode[i]:
            rows[m], cols[m], z[m] = rows[i], cols[i], z[i]
            m += 1
    return rows[:m], cols[:m], z[:m], n_depth
