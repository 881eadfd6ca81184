"""Scene anchoring: the fixed camera knows the depth of its background.

``background_depth`` renders the site model's planar depth once per camera pose; ``anchor``
brings a relative inverse-depth map to metres each frame by a robust fit of 1/z = a·r + b on
background pixels outside detections, and reports how well the background agrees (the anchor
quality, which also gates metric-depth models). ``CameraMotionDetector`` tracks background
landmarks against a reference frame: wind or tampering shows as a rotation in degrees.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from .camera import Camera
from .depth_map import MetricDepth
from .finite import box_floats
from .selection import abs_median_near


BACKGROUND_CHUNK_PX = 16384
"""Rays cast at once by ``background_depth``: whole-frame temporaries of a few arrays of (H·W, 3)
doubled the unit's resident memory for a moment at every start (+60 MB at 640 × 360)."""


def _planar(camera: Camera, t: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    return t * (dirs @ camera.pose.R_cw[:, 2])


def _ray_prism(origin: np.ndarray, dirs: np.ndarray, prism) -> np.ndarray:
    """Ray parameter (N,) of the first hit on a vertical prism's walls or caps; inf for misses."""
    fp = prism.footprint
    best = np.full(len(dirs), np.inf)
    o = origin
    dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        for a, b in zip(fp, np.roll(fp, -1, axis=0)):
            e = b - a
            denom = dx * e[1] - dy * e[0]
            ax, ay = a[0] - o[0], a[1] - o[1]
            t = (ax * e[1] - ay * e[0]) / denom
            s = (ax * dy - ay * dx) / denom
            z = o[2] + t * dz
            hit = (np.abs(denom) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1) \
                & (z >= prism.z_min) & (z <= prism.z_max)
            best = np.where(hit & (t < best), t, best)
        zmid = 0.5 * (prism.z_min + prism.z_max)
        for zc in (prism.z_min, prism.z_max):
            t = (zc - o[2]) / dz
            p = o + t[:, None] * dirs
            cand = np.flatnonzero((dz != 0) & (t > 0) & (t < best))
            if cand.size:
                q = p[cand].copy()
                q[:, 2] = zmid
                inside = prism.contains(q)
                best[cand[inside]] = t[cand[inside]]
    return best


def background_depth(site, camera: Camera | None = None, size: tuple[int, int] | None = None,
                     *, include_towers: bool = False) -> np.ndarray:
    """Planar depth (H, W) of the site model seen by ``camera`` (default the site's), at image
    ``size`` (width, height; default the camera's). Ground by ray casting; NaN where the ray
    meets nothing (sky). ``include_towers`` adds the tower body prisms, which suits solid poles
    but not lattice towers, whose body is mostly see-through. Compute once per camera pose."""
    cam = camera or site.camera
    if size is not None and tuple(size) != cam.size:
        cam = Camera(cam.intrinsics.scaled(int(size[0]), int(size[1])), cam.pose)
    w, h = cam.size
    grid = cam.pixel_grid()
    z = np.empty(len(grid))
    step = max(1, BACKGROUND_CHUNK_PX // max(1, w)) * w
    for i in range(0, len(grid), step):
        z[i:i + step] = _background_rays(site, cam, grid[i:i + step], include_towers)
    return z.reshape(h, w)


def _background_rays(site, cam: Camera, uv: np.ndarray, include_towers: bool) -> np.ndarray:
    """``background_depth`` of the pixels ``uv`` (N, 2): the rays of a block of image rows."""
    origin, dirs = cam.rays(uv)
    hits = site.ground.intersect(origin, dirs)
    t = np.einsum("ij,ij->i", hits - origin, dirs)
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
    if include_towers:
        for tower in site.towers:
            for prism in tower.body:
                t = np.minimum(t, _ray_prism(origin, dirs, prism))
    z = _planar(cam, t, dirs)
    z[~np.isfinite(z)] = np.nan
    return z


@dataclass(frozen=True)
class AnchorResult:
    """Fit 1/z = a·r + b (a = 1, b = 0 for metric models), the metric depth (NaN where the
    fit predicts no positive depth; converted where it is read, ``depth_map``), the robust
    relative residual on the background (1.4826 · median |z_pred / z_site − 1|), the share of
    background samples within the inlier tolerance, and whether the anchor is good enough to
    use (else ``reason``)."""

    a: float
    b: float
    depth: MetricDepth
    residual: float
    inlier_fraction: float
    ok: bool
    reason: str = ""
    n_samples: int = 0

    @property
    def metric_depth(self) -> np.ndarray:
        """The whole metric map (H, W)."""
        return self.depth.full()


def box_mask(shape: tuple[int, int], boxes, margin_px: float = 0.0) -> np.ndarray:
    """Boolean (H, W) mask of the pixels inside any box (x1, y1, x2, y2), grown by margin_px;
    non-finite boxes are ignored."""
    h, w = shape
    m = np.zeros((h, w), dtype=bool)
    for box in boxes:
        try:
            x1, y1, x2, y2 = box_floats(box)
        except (TypeError, ValueError):
            continue
        if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
            continue
        c0 = max(0, int(math.floor(x1 - margin_px)))
        c1 = min(w, int(math.ceil(x2 + margin_px)) + 1)
        r0 = max(0, int(math.floor(y1 - margin_px)))
        r1 = min(h, int(math.ceil(y2 + margin_px)) + 1)
        if c1 > c0 and r1 > r0:
            m[r0:r1, c0:c1] = True
    return m


def _failed(shape, reason: str, n: int = 0, a=math.nan, b=math.nan, depth: MetricDepth | None = None) -> AnchorResult:
    md = MetricDepth.of(np.full(shape, np.nan)) if depth is None else depth
    return AnchorResult(a, b, md, math.nan if depth is None else math.inf, 0.0, False, reason, n)


def _rel_errors(pred_inv: np.ndarray, y: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.where(pred_inv > 0, y / pred_inv - 1.0, np.inf)
    return e


def background_samples(background, seed: int = 0) -> np.ndarray:
    """Flat indices of the pixels with a finite positive site depth, in one random order drawn
    from ``seed``: where ``anchor`` samples. Static for a camera; a caller that anchors every
    frame passes them (``anchor(samples=)``). ``anchor`` takes the first ``max_samples`` of them
    that are usable in the frame, a uniform random subset of the usable pixels, without scanning
    the whole image or drawing a new sample every frame."""
    b = np.asarray(background, dtype=float).reshape(-1)
    return np.random.default_rng(seed).permutation(np.flatnonzero(np.isfinite(b) & (b > 0)))


def anchor(relative, background, exclude_boxes=(), *, metric: bool = False,
           box_margin_px: float = 4.0, max_samples: int = 4000, ransac_iterations: int = 64,
           inlier_rel: float = 0.05, max_residual: float = 0.08,
           min_inlier_fraction: float = 0.6, min_samples: int = 200, seed: int = 0,
           samples: np.ndarray | None = None) -> AnchorResult:
    """Anchor a depth network's output to the site's background depth.

    ``relative``: the network's relative inverse depth (larger = nearer), or metric depth (m)
    with ``metric=True`` (no fit, residual check only). ``background``: background_depth() at
    the same size. Background samples are pixels with finite positive site depth and finite
    network output, outside ``exclude_boxes`` grown by ``box_margin_px``: the first
    ``max_samples`` of them in ``background_samples``' random order (deterministic per seed).
    RANSAC on sample pairs (slope must be positive; candidates scored on the first
    RANSAC_SCORE_SAMPLES), then Huber IRLS on the RANSAC consensus, residuals measured as
    relative depth error. Two-point samples make 64 iterations ample: at half the samples wild,
    the chance that none of 64 pairs is clean is 0.75⁶⁴ ≈ 1e-8.
    ``samples``: ``background_samples(background, seed)``, when the caller keeps them.
    Never raises on bad input: the result says ``ok=False`` with the reason.
    """
    r = np.asarray(relative)
    if r.dtype != np.float32:       # a network's float32 output is read as it is, not copied
        r = np.asarray(r, dtype=float)
    bg = np.asarray(background, dtype=float)
    if r.ndim != 2:
        return _failed(np.shape(bg) if bg.ndim == 2 else (0, 0),
                       f"depth output must be 2-D, got shape {r.shape}")
    if bg.shape != r.shape:
        return _failed(r.shape, f"background depth {bg.shape} and network output {r.shape} differ in size")
    excluded = box_mask(r.shape, exclude_boxes, box_margin_px)
    if samples is None:
        samples = background_samples(bg, seed)
    idx = _usable_first(r, np.asarray(samples, dtype=np.int64), excluded, metric, int(max_samples))
    n = int(idx.size)
    if metric:
        depth = MetricDepth.metric(r)
        if n < min_samples:
            return _failed(r.shape, f"only {n} background pixels to check (need {min_samples})",
                           n, 1.0, 0.0, depth)
        e = np.asarray(r.ravel()[idx], dtype=float) / bg.ravel()[idx] - 1.0
        return _verdict(1.0, 0.0, depth, e, n, inlier_rel, max_residual, min_inlier_fraction)
    if n < min_samples:
        return _failed(r.shape, f"only {n} background pixels to fit (need {min_samples})", n)
    x = r.ravel()[idx].astype(float)
    y = 1.0 / bg.ravel()[idx]
    # the spread of the outer 5 % order statistics: only "is the output flat?" is asked of it
    k5, k95 = int(0.05 * (n - 1)), math.ceil(0.95 * (n - 1))
    part = np.partition(x, (k5, k95))
    spread = float(part[k95] - part[k5])
    if not spread > 1e-9 * max(1.0, float(np.max(np.abs(x)))):
        return _failed(r.shape, "network output is flat over the background: no scale to fit", n)
    a, b = _ransac(x, y, ransac_iterations, inlier_rel, seed)
    if not (math.isfinite(a) and a > 0):
        return _failed(r.shape, "no line with positive slope fits the background "
                                "(is the output inverse depth?)", n)
    a, b = _huber(x, y, a, b, inlier_rel)
    if not (math.isfinite(a) and math.isfinite(b) and a > 0):
        return _failed(r.shape, "robust refit degenerated (non-positive slope)", n)
    return _verdict(a, b, MetricDepth.inverse(r, a, b), _rel_errors(a * x + b, y), n, inlier_rel, max_residual,
                    min_inlier_fraction)


def _verdict(a, b, depth, e, n, inlier_rel, max_residual, min_inlier_fraction) -> AnchorResult:
    med, inside = _abs_median_share(np.ascontiguousarray(e, dtype=float), float(inlier_rel))
    residual = float(1.4826 * med)
    inl = float(inside)
    reasons = []
    if not residual <= max_residual:
        reasons.append(f"residual {residual:.3f} > {max_residual:g}")
    if inl < min_inlier_fraction:
        reasons.append(f"inlier fraction {inl:.2f} < {min_inlier_fraction:g}")
    return AnchorResult(float(a), float(b), depth, residual, inl, not reasons, "; ".join(reasons), n)


# RANSAC only picks the line the robust refit starts from: its candidates are scored on this many
# samples, which tell a good line from a wild one as well as all of them do.
RANSAC_SCORE_SAMPLES = 1000


def _ransac(x, y, iterations: int, tol: float, seed: int) -> tuple[float, float]:
    rng = np.random.default_rng(seed + 1)
    i = rng.integers(0, len(x), size=iterations)
    j = rng.integers(0, len(x), size=iterations)
    dx = x[i] - x[j]
    good = np.abs(dx) > 1e-12
    if not good.any():
        return math.nan, math.nan
    a = (y[i] - y[j])[good] / dx[good]
    b = y[i][good] - a * x[i][good]
    keep = a > 0
    if not keep.any():
        return math.nan, math.nan
    a, b = a[keep], b[keep]
    m = min(len(x), RANSAC_SCORE_SAMPLES)    # x is in random order: its head is a random subset
    best = int(np.argmax(_consensus(a, b, x[:m], y[:m], tol)))
    return float(a[best]), float(b[best])


@njit(cache=True, nogil=True)
def _usable_first(r, samples, excluded, metric, limit):
    """The first ``limit`` of the background pixels ``samples`` (flat indices, in their order)
    with a finite network output (positive for a metric model) outside the excluded pixels."""
    rf, xf = r.reshape(-1), excluded.reshape(-1)
    out = np.empty(min(samples.size, max(limit, 0)), dtype=np.int64)
    n = 0
    for i in samples:
        if n >= out.size:
            break
        v = rf[i]
        if np.isfinite(v) and not xf[i] and (not metric or v > 0):
            out[n] = i
            n += 1
    return out[:n]


@njit(cache=True, nogil=True)
def _abs_median_share(e, tol):
    """(median of |e|, share of |e| < tol), a non-finite error counting as infinite."""
    if e.size == 0:
        return np.nan, np.nan
    a = np.empty(e.size)
    inside = 0
    for i in range(e.size):
        v = abs(e[i]) if np.isfinite(e[i]) else np.inf
        a[i] = v
        if v < tol:
            inside += 1
    return np.median(a), inside / e.size


@njit(cache=True, nogil=True)
def _consensus(a, b, x, y, tol):
    """Per candidate line (a[k], b[k]): how many samples it predicts within ``tol`` (relative)."""
    counts = np.zeros(len(a), dtype=np.int64)
    for k in range(len(a)):
        n = 0
        for i in range(len(x)):
            pred = a[k] * x[i] + b[k]
            if pred > 0 and abs(y[i] / pred - 1.0) < tol:
                n += 1
        counts[k] = n
    return counts


def _huber(x, y, a, b, tol: float, iterations: int = 10) -> tuple[float, float]:
    """Huber IRLS of y ≈ a·x + b in relative units ((pred − y)/y) on the points within 3·tol of
    the starting line."""
    e = _rel_errors(a * x + b, y)
    gate = np.abs(e) < 3 * tol
    if gate.sum() < 2:
        return a, b
    a, b = _irls(x[gate], y[gate], float(a), float(b), iterations)
    return float(a), float(b)


# the bracket around the last iteration's median residual within which the next is selected
# (a speed setting only: outside it the median is selected from every residual, the same value)
IRLS_MEDIAN_BRACKET = 0.03


@njit(cache=True, nogil=True)
def _irls(xs, ys, a, b, iterations):
    """Huber-weighted least squares of (a·x + b)/y ≈ 1 from (a, b): the normal equations of
    the two unknowns solved in closed form each iteration, the scale from the median residual
    (selected near the last iteration's, which it seldom leaves)."""
    n = len(xs)
    A0 = xs / ys
    A1 = 1.0 / ys
    res = np.empty(n)
    buf = np.empty(n)
    med = np.nan
    for _ in range(iterations):
        for i in range(n):
            res[i] = A0[i] * a + A1[i] * b - 1.0
        med = abs_median_near(res, buf, med, IRLS_MEDIAN_BRACKET)
        scale = max(1.4826 * med, 1e-6)
        k = 1.345 * scale
        m00 = m01 = m11 = r0 = r1 = 0.0
        for i in range(n):
            ar = abs(res[i])
            w = 1.0 if ar <= k else k / max(ar, 1e-300)
            m00 += A0[i] * A0[i] * w
            m01 += A0[i] * A1[i] * w
            m11 += A1[i] * A1[i] * w
            r0 += A0[i] * w
            r1 += A1[i] * w
        det = m00 * m11 - m01 * m01
        if not abs(det) > 1e-300:
            break
        s0 = (r0 * m11 - m01 * r1) / det
        s1 = (m00 * r1 - m01 * r0) / det
        if not (np.isfinite(s0) and np.isfinite(s1)):
            break
        done = abs(s0 - a) <= 1e-10 * abs(a) and abs(s1 - b) <= 1e-10 * max(abs(b), 1e-12)
        a, b = s0, s1
        if done:
            break
    return a, b


@dataclass(frozen=True)
class MotionResult:
    """Camera rotation against the reference frame: total angle (deg), its in-plane part (roll,
    deg), the median landmark shift (px), landmark counts, ``moved`` when the angle exceeds the
    threshold or the landmarks are lost (tampering, a covered lens), and ``ok`` when the estimate
    itself could be made (else ``reason``)."""

    moved: bool
    angle_deg: float
    roll_deg: float
    shift_px: tuple[float, float]
    n_tracked: int
    n_reference: int
    ok: bool
    reason: str = ""


def _grey(image) -> np.ndarray:
    im = np.asarray(image)
    if im.ndim == 3 and im.shape[2] == 1:
        im = im[:, :, 0]
    if im.ndim == 3:
        im = cv2.cvtColor(np.ascontiguousarray(im[:, :, :3]), cv2.COLOR_BGR2GRAY)
    if im.dtype != np.uint8:
        f = np.nan_to_num(im.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        lo, hi = float(f.min(initial=0.0)), float(f.max(initial=0.0))
        im = ((f - lo) * (255.0 / (hi - lo)) if hi > lo else f * 0).astype(np.uint8)
    return np.ascontiguousarray(im)


def _bearings(camera: Camera, uv: np.ndarray) -> np.ndarray:
    xy = camera.normalised(uv)
    v = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _kabsch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rotation R minimising Σ|R p_i − q_i|² for unit vectors (rows)."""
    U, _, Vt = np.linalg.svd(p.T @ q)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


class CameraMotionDetector:
    """Landmarks (Shi–Tomasi corners) of a reference frame tracked by pyramidal LK flow into
    each checked frame (forward–backward consistent only); the camera rotation comes from the
    matched bearing vectors (Kabsch, trimmed twice against moving objects), so it is in degrees
    through the focal length and needs no scene depth. ``mask`` (H, W, nonzero = usable) keeps
    landmarks off regions that move by themselves."""

    def __init__(self, reference_image, camera: Camera, *, threshold_deg: float = 0.3,
                 max_corners: int = 400, mask=None, min_landmarks: int = 12,
                 min_tracked_fraction: float = 0.3) -> None:
        self.camera = camera
        self.threshold_deg = float(threshold_deg)
        self.min_landmarks = int(min_landmarks)
        self.min_tracked_fraction = float(min_tracked_fraction)
        self.reference = _grey(reference_image)
        self.landmarks = np.empty((0, 1, 2), np.float32)
        if self.reference.ndim != 2 or min(self.reference.shape) < 16:
            return
        m = None if mask is None else (np.asarray(mask) != 0).astype(np.uint8)
        if m is not None and m.shape != self.reference.shape:
            m = None
        h, w = self.reference.shape
        corners = cv2.goodFeaturesToTrack(self.reference, maxCorners=int(max_corners),
                                          qualityLevel=0.01, minDistance=max(5, min(h, w) // 40),
                                          mask=m, blockSize=7)
        if corners is not None:
            self.landmarks = corners.astype(np.float32)

    def check(self, image) -> MotionResult:
        n_ref = len(self.landmarks)
        nan2 = (math.nan, math.nan)
        if n_ref < self.min_landmarks:
            return MotionResult(False, math.nan, math.nan, nan2, 0, n_ref, False,
                                f"reference frame has {n_ref} landmarks (need {self.min_landmarks})")
        cur = _grey(image)
        if cur.shape != self.reference.shape:
            return MotionResult(True, math.nan, math.nan, nan2, 0, n_ref, False,
                                f"frame size {cur.shape[::-1]} differs from the reference "
                                f"{self.reference.shape[::-1]}")
        lk = dict(winSize=(21, 21), maxLevel=3,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.reference, cur, self.landmarks, None, **lk)
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(cur, self.reference, p1, None, **lk)
        p0 = self.landmarks.reshape(-1, 2).astype(float)
        p1 = p1.reshape(-1, 2).astype(float)
        fb = np.linalg.norm(p0r.reshape(-1, 2) - p0, axis=1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < 1.0) & np.all(np.isfinite(p1), axis=1)
        n = int(good.sum())
        if n < max(self.min_landmarks, self.min_tracked_fraction * n_ref):
            return MotionResult(True, math.nan, math.nan, nan2, n, n_ref, False,
                                f"landmarks lost: {n} of {n_ref} tracked (view changed or blocked)")
        a, b = _bearings(self.camera, p0[good]), _bearings(self.camera, p1[good])
        keep = np.ones(n, dtype=bool)
        R = np.eye(3)
        for _ in range(3):
            R = _kabsch(a[keep], b[keep])
            err = np.linalg.norm(a @ R.T - b, axis=1)
            lim = max(3.0 * float(np.median(err[keep])), 0.5 / self.camera.intrinsics.fx)
            new = err <= lim
            if new.sum() < self.min_landmarks or np.array_equal(new, keep):
                break
            keep = new
        angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))))
        roll = math.degrees(math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1]))
        shift = np.median(p1[good] - p0[good], axis=0)
        return MotionResult(angle > self.threshold_deg, angle, roll,
                            (float(shift[0]), float(shift[1])), int(keep.sum()), n_ref, True)
