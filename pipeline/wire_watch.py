"""Foreign objects on the conductors, seen as a lasting change on the wires' own pixels.

A kite, a balloon or a plastic sheet caught on a phase is 2-4 px at the unit's resolution, too
small for the detector (its recall under 12 px is a few per cent, docs/evaluation.md). But the
site is calibrated, so the pixels each conductor crosses are known, and against the sky they
hardly change from frame to frame. A watcher keeps a slow background of those pixels only and
reports a blob that differs from it, stays in place and is object-sized at the wire's range:

* the corridor: each conductor's sag envelope projected into the image, ``half_width_px`` wide,
  where the site model sees sky behind it (against the ground a passing car would look the same);
* per frame: a pixel is foreground when it differs from the background by more than
  ``k_noise`` times its own mean deviation and by ``min_contrast``; foreground pixels are not
  learnt, the rest move the background (rate ``alpha``) and their deviation (rate ``beta``).
  A pixel's own deviation is what keeps the edges of what the site model does not know (a tree
  on the horizon, a lattice tower's members, the wire itself) from flickering into blobs as the
  camera sways; nothing is reported in the first ``warmup_s`` while it is learnt;
* a blob is reported once it has been seen in most frames of the last ``persist_s`` seconds
  within ``max_drift_px`` of where it was, so a bird crossing the wire is not one;
* a blob larger than ``max_size_m`` at the wire's range is not an object on it (a swaying wire,
  a cloud edge); a change over more than ``max_change_share`` of the corridor is
  the camera or the light, and restarts the background; so does one over that share of one
  conductor's corridor that runs along metres of it (the wire blown aside by the wind), so the
  watch pauses for its warm-up while a wire moves;
* pixels inside the detector's boxes, grown by ``BOX_MARGIN`` of their larger side, are left to
  the detector: a boom tip or hook rope a crane's box cuts off is the crane's, not an object on
  the wire.

Where a blob sits, its range along the ray is not measured: it is taken to be the wire's (the
ray meets the conductor's vertical plane there), and the report says so. That is what makes a
lasting blob on a phase an alarm; a balloon floating far behind the wire in the same pixels for
seconds would raise one too.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import Camera

HALF_WIDTH_PX = 3
MIN_CONTRAST = 16.0
K_NOISE = 5.0
ALPHA = 0.05
BETA = 0.02
WARMUP_S = 2.0
PERSIST_S = 0.5
MAX_DRIFT_PX = 3.0
MAX_SIZE_M = 4.0
MAX_CHANGE_SHARE = 0.05
MIN_PIXELS = 2
WIRE_MOVED_SPAN = 3.0
BOX_MARGIN = 0.25
BOX_MARGIN_PX = 3.0
SAMPLE_M = 0.25
NEAR_PLANE_M = 0.5


@dataclass(frozen=True)
class WireObject:
    """A lasting blob on conductor ``conductor_id``: its box (frame pixels), its pixels' points
    where their rays meet the conductor's vertical plane (N, 3), their median planar depth, its
    size across the rays at that depth (m), and since when it has been seen."""

    conductor_id: str
    box: tuple[float, float, float, float]
    points: np.ndarray
    depth_m: float
    size_m: float
    since: float


@dataclass
class _Candidate:
    centre: np.ndarray
    first: float
    seen: list = field(default_factory=list)     # (t, hit)


class WireCorridor:
    """The pixels behind which each conductor runs against the sky, with each pixel's point on
    the conductor's vertical plane (site frame) and its planar depth."""

    def __init__(self, site, camera: Camera, sky: np.ndarray, half_width_px: int = HALF_WIDTH_PX):
        w, h = camera.size
        # per conductor, each pixel's distance to its projected curves (nominal and sag
        # extremes); a corridor pixel belongs to the nearest conductor, where two run close
        near = np.full((h, w), np.inf, np.float32)
        label = np.zeros((h, w), np.uint8)
        for ci, cond in enumerate(site.conductors[:254]):
            line_mask = np.zeros((h, w), np.uint8)
            for curve in [cond.curve] + list(cond.envelope_extremes() or ()):
                uv, z = camera.project(curve.sample(SAMPLE_M))
                ok = (z > NEAR_PLANE_M) & np.all(np.isfinite(uv), axis=1)
                uv = np.clip(uv, -4 * w, 5 * w)
                # one polyline per run of points in front of the camera
                breaks = np.flatnonzero(np.diff(ok.astype(np.int8)) != 0) + 1
                for run in np.split(np.arange(len(uv)), breaks):
                    if len(run) >= 2 and ok[run[0]]:
                        line = np.round(uv[run] * 16).astype(np.int32).reshape(-1, 1, 2)
                        cv2.polylines(line_mask, [line], False, 1, 1, cv2.LINE_8, 4)
            if not line_mask.any():
                continue
            dist = cv2.distanceTransform(1 - line_mask, cv2.DIST_L2, 3)
            closer = (dist <= half_width_px) & (dist < near)
            label[closer] = ci + 1
            near = np.minimum(near, dist)
        label[~sky] = 0
        rows, cols = np.nonzero(label)
        self.rows, self.cols = rows, cols
        self.conductor = label[rows, cols].astype(np.int32) - 1
        self.ids = tuple(c.id for c in site.conductors)
        self.size = (w, h)
        self.fx = float(camera.intrinsics.fx)
        # where each pixel's ray meets its conductor's vertical plane
        origin, dirs = camera.rays(np.column_stack([cols, rows]).astype(float))
        self.points = np.full((len(rows), 3), np.nan)
        for ci, cond in enumerate(site.conductors[:254]):
            sel = self.conductor == ci
            if not sel.any():
                continue
            p1, p2 = cond.p1, cond.p2
            along = np.array([p2[0] - p1[0], p2[1] - p1[1], 0.0])
            normal = np.array([-along[1], along[0], 0.0])
            normal /= max(np.linalg.norm(normal), 1e-12)
            denom = dirs[sel] @ normal
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((p1 - origin) @ normal) / denom
            t = np.where(np.isfinite(t) & (t > NEAR_PLANE_M), t, np.nan)
            self.points[sel] = origin + t[:, None] * dirs[sel]
        self.depth = (self.points - camera.pose.centre) @ camera.pose.R_cw[:, 2]
        usable = np.isfinite(self.depth)
        self.rows, self.cols, self.conductor = self.rows[usable], self.cols[usable], self.conductor[usable]
        self.points, self.depth = self.points[usable], self.depth[usable]
        self.per_conductor = np.bincount(self.conductor, minlength=len(self.ids))
        if len(self.rows):
            self.bounds = (int(self.cols.min()), int(self.rows.min()), int(self.cols.max()) + 1, int(self.rows.max()) + 1)
        else:
            self.bounds = (0, 0, 0, 0)
        # the pixels inside the bounding window, which is all of a frame the watch converts to grey
        self.window_rows, self.window_cols = self.rows - self.bounds[1], self.cols - self.bounds[0]

    def __len__(self) -> int:
        return len(self.rows)


class WireWatch:
    """Frame-by-frame watcher of the corridor (see the module docstring). ``update`` takes the
    frames in capture order."""

    def __init__(self, corridor: WireCorridor, *, alpha: float = ALPHA, beta: float = BETA,
                 k_noise: float = K_NOISE, min_contrast: float = MIN_CONTRAST, warmup_s: float = WARMUP_S,
                 persist_s: float = PERSIST_S, max_drift_px: float = MAX_DRIFT_PX,
                 max_size_m: float = MAX_SIZE_M, max_change_share: float = MAX_CHANGE_SHARE):
        self.corridor = corridor
        self.alpha, self.beta, self.k_noise, self.min_contrast = alpha, beta, k_noise, min_contrast
        self.warmup_s = warmup_s
        self.persist_s, self.max_drift_px, self.max_size_m = persist_s, max_drift_px, max_size_m
        self.max_change_share = max_change_share
        self.background: np.ndarray | None = None
        self.deviation: np.ndarray | None = None
        self._since = 0.0
        self._frames = 0
        self._candidates: list[_Candidate] = []
        self.restarts = 0

    def reset(self) -> None:
        """Forget the background (the camera moved): it is learnt again from the next frame."""
        self.background = None
        self._candidates = []

    def _learn_from(self, t: float, values: np.ndarray) -> None:
        self.background, self.deviation, self._since = values, np.zeros_like(values), t
        self._frames = 0
        self._candidates = []

    def update(self, t: float, image: np.ndarray, boxes=()) -> list[WireObject]:
        c = self.corridor
        if len(c) == 0 or tuple(image.shape[1::-1]) != c.size:
            return []          # nothing to watch, or not a frame of this camera (a test's stand-in)
        # only the corridor's bounding window is converted to grey (a fourteenth of the 110 kV
        # example's frame)
        c0, r0, c1, r1 = c.bounds
        window = image[r0:r1, c0:c1]
        grey = window if window.ndim == 2 else cv2.cvtColor(window, cv2.COLOR_BGR2GRAY)
        values = grey[c.window_rows, c.window_cols].astype(np.float32)
        if self.background is None:
            self._learn_from(t, values)
            return []
        diff = values - self.background
        size = np.abs(diff)
        warm = t - self._since >= self.warmup_s - 1e-9
        fg = (size > np.maximum(self.k_noise * self.deviation, self.min_contrast)) if warm else np.zeros(len(diff), bool)
        for box in boxes:
            x1, y1, x2, y2 = (float(v) for v in box)
            m = max(BOX_MARGIN_PX, BOX_MARGIN * max(x2 - x1, y2 - y1))
            fg &= ~((c.cols >= x1 - m) & (c.cols <= x2 + m) & (c.rows >= y1 - m) & (c.rows <= y2 + m))
        on = np.flatnonzero(fg)
        if len(on) > self.max_change_share * len(c) or self._a_wire_moved(on):
            self.restarts += 1
            self._learn_from(t, values)
            return []
        self.background = np.where(fg, self.background, self.background + self.alpha * diff)
        # the first frames set the deviation at once, so the warm-up need not outlast 1 / beta
        self._frames += 1
        rate = max(self.beta, 1.0 / self._frames)
        self.deviation = np.where(fg, self.deviation, self.deviation + rate * (size - self.deviation))
        if not warm:
            return []
        return self._persist(t, self._blobs(on))

    def _a_wire_moved(self, on: np.ndarray) -> bool:
        """Whether one conductor's own corridor changed over more than ``max_change_share`` of
        it, spread along more than ``WIRE_MOVED_SPAN`` × ``max_size_m`` of the wire: the wire
        itself was blown aside (or the camera shifted a little), which leaves a long trail no
        object on it would. Left alone, the trail breaks into object-sized pieces within seconds."""
        c = self.corridor
        if len(on) == 0:
            return False
        counts = np.bincount(c.conductor[on], minlength=len(c.ids))
        for ci in np.flatnonzero(counts > self.max_change_share * c.per_conductor):
            idx = on[c.conductor[on] == ci]
            span_px = float(np.hypot(np.ptp(c.cols[idx]), np.ptp(c.rows[idx])))
            if span_px * float(np.median(c.depth[idx])) / c.fx > WIRE_MOVED_SPAN * self.max_size_m:
                return True
        return False

    def _blobs(self, on: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Connected groups of foreground corridor pixels: (centre (u, v), their corridor indices)."""
        c = self.corridor
        if len(on) < MIN_PIXELS:
            return []
        x0, y0, x1, y1 = c.bounds
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        mask[c.rows[on] - y0, c.cols[on] - x0] = 1
        n, labels = cv2.connectedComponents(mask, connectivity=8)
        lab = labels[c.rows[on] - y0, c.cols[on] - x0]
        out = []
        for k in range(1, n):
            idx = on[lab == k]
            if len(idx) < MIN_PIXELS:
                continue
            out.append((np.array([c.cols[idx].mean(), c.rows[idx].mean()]), idx))
        return out

    def _persist(self, t: float, blobs) -> list[WireObject]:
        c = self.corridor
        matched: set[int] = set()
        for cand in self._candidates:
            hit = None
            for j, (centre, _) in enumerate(blobs):
                if j not in matched and np.hypot(*(centre - cand.centre)) <= self.max_drift_px:
                    hit = j
                    break
            cand.seen.append((t, hit))
            if hit is not None:
                matched.add(hit)
        for j, (centre, _) in enumerate(blobs):
            if j not in matched:
                self._candidates.append(_Candidate(centre, t, [(t, j)]))
        out, kept = [], []
        for cand in self._candidates:
            cand.seen = [(ts, h) for ts, h in cand.seen if t - ts <= self.persist_s + 1e-9]
            hits = [h for _, h in cand.seen if h is not None]
            if not hits:
                continue
            kept.append(cand)
            if t - cand.first < self.persist_s - 1e-9 or len(hits) < 0.8 * len(cand.seen):
                continue
            if cand.seen[-1][1] is None:
                continue
            _, idx = blobs[cand.seen[-1][1]]
            obj = self._object(idx, cand.first)
            if obj is not None:
                out.append(obj)
        self._candidates = kept
        return out

    def _object(self, idx: np.ndarray, since: float) -> WireObject | None:
        """The blob as an object on the conductor most of its pixels belong to (where two wires'
        corridors meet, the others' rays cross other planes and would spread it over metres)."""
        c = self.corridor
        ci = int(np.bincount(c.conductor[idx]).argmax())
        idx = idx[c.conductor[idx] == ci]
        depth = float(np.median(c.depth[idx]))
        box = (float(c.cols[idx].min()) - 0.5, float(c.rows[idx].min()) - 0.5,
               float(c.cols[idx].max()) + 0.5, float(c.rows[idx].max()) + 0.5)
        # the size the camera sees across its rays: along them nothing is measured, and where a
        # wire runs away from the camera one pixel spans metres of it
        size = max(box[2] - box[0], box[3] - box[1]) * depth / c.fx
        if size > self.max_size_m:
            return None
        return WireObject(c.ids[ci], box, c.points[idx], depth, size, since)
