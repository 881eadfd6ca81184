"""GCDR: geometry-constrained depth refinement of one detected object (docs/architecture.md).

Three depth cues, each a Laplace variable with value ``z`` (planar depth, m) and scale ``b``
(variance 2b², so the Gaussian-equivalent σ is √2·b):

* ``height``: z = f·H / h_px from the class height prior H ± σ_H, or from a detector's 3D-height
  head with its predicted log-variance (GUPNet: s_geo = s_H + 2(log f − log h_px));
* ``ground``: the ray through the bottom centre of the box meets the site's ground model;
* ``network``: the median anchored depth of the object's foreground pixels, its scale grown with
  range by the distance-sensitivity factor (DSF, method.md Eq. 9).

``fuse`` combines the valid cues by inverse variance after dropping any cue that disagrees with
the weighted consensus of the others by more than 3σ. Every failure is a cue dropped with a
reason (or an object result with z = NaN and a reason), never an exception.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from collections.abc import Iterable, Mapping

import numpy as np
from numba import njit

from .camera import Camera, Intrinsics
from .finite import box_floats, finite_or_none
from .selection import middle

SQRT2 = math.sqrt(2.0)
PIXEL_SIGMA = 1.5
"""σ (px) of one edge of a labelled box (truth boxes, oracle runs): the mask's pixel quantisation
and anti-aliasing. A detector's edges err by more; its manifest says by how much (BoxEdgeSigma)."""
MIN_BOX_PX = 4.0
"""Boxes shorter than this carry no usable height cue (one pixel is a quarter of the height)."""
MIN_ANY_BOX_PX = 1.0
"""A box narrower or shorter than one pixel is no measurement at all. A person 100 m away is a
2 x 6 px box at 640 x 360 and a kite on the wire 2 x 3 px: their ground contact (or their network
depth) still ranges them, with the pixel quantisation in σ."""
BORDER_PX = 1.0
"""A box edge within this many pixels of the image edge counts as touching it (truncated)."""
GROUND_SIGMA_M = 0.05
"""How far the site's ground may lie from its model under a ground contact (m): part of the
ground cue's σ."""
MIN_NETWORK_PIXELS = 5
REJECT_SIGMA = 3.0
TRUNCATION_REL_SIGMA = 0.05
"""Relative depth σ added (in quadrature) per image side that cuts the box: what is left of a
truncated object is not the whole object, so its median depth and the bottom-centre contact of
its visible part stand for the object less well. An engineering assumption (5 % per side), not a
fitted figure; it only ever widens σ."""
CONFLICT_RATIO = 2.0
"""Cues that disagree "beyond reason": the largest valid cue over the smallest above this ratio.
Then one of them is grossly wrong and which is unknown, so the result carries ``conflict`` and
the unit raises HAZARD_UNMEASURED (at least WARNING). σ is not grown to span the cues: on the
product path a false detection cut by the border then read d_low ≈ 0 and raised ALARM on
traffic_far (a negative scenario) for 204 of 250 frames; the fused range, with its 3σ rejection,
stays what the distance alarm is judged on."""


@dataclass(frozen=True)
class Cue:
    """One depth cue: Laplace value ``z`` (m) and scale ``b`` (m); ``reason`` says why invalid."""

    name: str
    z: float
    b: float
    valid: bool
    reason: str = ""

    @property
    def variance(self) -> float:
        return 2.0 * self.b * self.b

    @property
    def sigma(self) -> float:
        return SQRT2 * self.b

    def as_dict(self) -> dict:
        return {"z": finite_or_none(self.z), "b": finite_or_none(self.b), "sigma": finite_or_none(self.sigma),
                "valid": self.valid, "reason": self.reason}



def invalid(name: str, reason: str) -> Cue:
    return Cue(name, math.nan, math.nan, False, reason)


def _laplace(name: str, z: float, sigma: float) -> Cue:
    if not (math.isfinite(z) and math.isfinite(sigma)) or z <= 0 or sigma <= 0:
        return invalid(name, f"non-finite or non-positive estimate (z={z}, σ={sigma})")
    return Cue(name, float(z), float(sigma) / SQRT2, True)


@dataclass(frozen=True)
class ClassPrior:
    """What GCDR knows about a class: physical height H ± σ_H (m), whether the height prior
    applies (``height_prior = false`` for cranes and other classes whose height varies), and
    how far behind its visible ground contact the object's reference point lies (m ± σ; 0
    measures to the nearest ground contact, half the footprint depth measures to its centre)."""

    height_m: float = math.nan
    height_sigma_m: float = math.nan
    height_prior: bool = True
    contact_offset_m: float = 0.0
    contact_offset_sigma_m: float = 0.0
    reach_m: float = math.nan
    """Articulated machines: the farthest its working parts (boom, arm, jib) can reach from the
    pivot, m; NaN for classes without one (config/hazard_classes.toml, with its source)."""
    pivot_height_m: float = 0.0
    """Height of that pivot above the ground contact, m."""
    ground_contact: bool = True
    """False for airborne classes (kite, balloon, bird): the ray through the box's bottom meets
    the ground far behind them, so the ground cue would put a kite on the wire 100 m away."""


@dataclass(frozen=True)
class DistanceSensitivity:
    """DSF table: the network's relative depth error is multiplied by ``factors[k]`` in depth bin
    k, bins split at ``edges`` (m); len(factors) == len(edges) + 1.

    The default follows the trend monocular depth networks show (and the paper's Eq. 9 encodes):
    relative error is flat at close range and grows with range bin, roughly ×1.3 per doubling
    beyond 10 m. A depth manifest may state its network's own table (``dsf``, measured with
    ``towerwatch models sigmas`` on tuning recordings; docs/evaluation.md says why the
    bundled network's does not)."""

    edges: tuple[float, ...] = (10.0, 20.0, 40.0, 80.0, 160.0)
    factors: tuple[float, ...] = (1.0, 1.2, 1.5, 2.0, 2.6, 3.4)

    def __post_init__(self) -> None:
        e = np.asarray(self.edges, dtype=float)
        f = np.asarray(self.factors, dtype=float)
        if len(f) != len(e) + 1:
            raise ValueError(f"DSF needs len(factors) == len(edges) + 1, got {len(f)} and {len(e)}")
        if not (np.all(np.isfinite(e)) and np.all(np.diff(e) > 0) and np.all(e > 0)):
            raise ValueError("DSF edges must be positive and strictly increasing")
        if not (np.all(np.isfinite(f)) and np.all(f > 0)):
            raise ValueError("DSF factors must be positive")

    def factor(self, z):
        """Multiplier for depth(s) z; scalar in, float out."""
        if isinstance(z, float):        # one object's depth: without numpy's per-call overhead
            return float(self.factors[bisect.bisect_right(self.edges, z)])
        k = np.searchsorted(np.asarray(self.edges), np.asarray(z, dtype=float), side="right")
        out = np.asarray(self.factors, dtype=float)[k]
        return float(out) if np.ndim(out) == 0 else out


DEFAULT_DSF = DistanceSensitivity()


@dataclass(frozen=True)
class BoxEdgeSigma:
    """σ (px) of one box edge: √(floor_px² + (per_height · box height)²).

    A detector's box edges are off by about a pixel on small objects and by a few per cent of the
    height on large ones (a loose box around a crane's outriggers, a bottom edge in the grass
    below the tracks). The ground cue turns one pixel at the bottom edge into metres of depth,
    so its σ must carry the detector's real edge error, measured on recordings it was not
    trained on (the detector manifest's ``box_edge_sigma``, docs/evaluation.md)."""

    floor_px: float = PIXEL_SIGMA
    per_height: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.floor_px) and self.floor_px > 0):
            raise ValueError(f"box edge σ floor must be > 0 px, got {self.floor_px}")
        if not (math.isfinite(self.per_height) and self.per_height >= 0):
            raise ValueError(f"box edge σ per_height must be >= 0, got {self.per_height}")

    def px(self, box_height_px: float) -> float:
        return math.hypot(self.floor_px, self.per_height * max(0.0, float(box_height_px)))


LABEL_EDGE_SIGMA = BoxEdgeSigma()


def truncated_sides(box, image_size: tuple[int, int], border_px: float = BORDER_PX) -> tuple[str, ...]:
    """The image sides a box (x1, y1, x2, y2) touches: ("left", "top", "right", "bottom") subset."""
    try:
        x1, y1, x2, y2 = box_floats(box)
    except (TypeError, ValueError):
        return ()
    w, h = image_size
    out = []
    if x1 <= border_px - 0.5:
        out.append("left")
    if y1 <= border_px - 0.5:
        out.append("top")
    if x2 >= w - 0.5 - border_px:
        out.append("right")
    if y2 >= h - 0.5 - border_px:
        out.append("bottom")
    return tuple(out)


def check_box(box, image_size: tuple[int, int], min_box_px: float = MIN_BOX_PX) -> str:
    """Empty string for a usable box (x1, y1, x2, y2) in an image of (width, height); otherwise
    why not (non-finite, inverted, outside the image, too small)."""
    try:
        x1, y1, x2, y2 = box_floats(box)
    except (TypeError, ValueError):
        return f"box must be 4 numbers (x1, y1, x2, y2), got {box!r}"
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        return "box has non-finite coordinates"
    w, h = image_size
    if x2 <= x1 or y2 <= y1:
        return f"box is empty or inverted ({x1:g}, {y1:g}, {x2:g}, {y2:g})"
    if x2 < -0.5 or y2 < -0.5 or x1 > w - 0.5 or y1 > h - 0.5:
        return "box lies outside the image"
    if x2 - x1 < min_box_px or y2 - y1 < min_box_px:
        return f"box {x2 - x1:.3g}x{y2 - y1:.3g} px is below the {min_box_px:g} px minimum"
    return ""


def _box(box) -> tuple[float, float, float, float]:
    x1, y1, x2, y2 = box_floats(box)
    return x1, y1, x2, y2


def height_cue(box, camera: Camera | Intrinsics, height_m: float = math.nan,
               height_sigma_m: float = math.nan, *, log_var: float | None = None,
               enabled: bool = True, pixel_sigma: float = PIXEL_SIGMA,
               min_box_px: float = MIN_BOX_PX, border_px: float = BORDER_PX) -> Cue:
    """Height-prior depth z = f_y·H / h_px.

    With ``log_var`` (a height head's predicted log σ_H²) the depth log-variance is
    s_geo = log_var + 2(log f − log h_px); otherwise the relative error is σ_H / H. Both add the
    box-height quantisation term (two edges of ``pixel_sigma`` each). Given a posed ``Camera``
    instead of bare intrinsics, the depth is exact for an upright object (site z up) whose base
    is on the ray through the box's bottom centre and whose top is on the box's top row: the
    planar depth of its base, which f·H/h_px matches only for a level camera (a camera pitched by
    θ sees upright objects shortened by about cos θ). Invalid for classes without a height prior,
    boxes touching the top or bottom border (height truncated) and tiny boxes.
    """
    name = "height"
    if not enabled:
        return invalid(name, "class has height_prior = false")
    intrinsics = camera.intrinsics if isinstance(camera, Camera) else camera
    why = check_box(box, (intrinsics.width, intrinsics.height), MIN_ANY_BOX_PX)
    if why:
        return invalid(name, why)
    x1, y1, x2, y2 = _box(box)
    if y2 - y1 < min_box_px:
        return invalid(name, f"box {y2 - y1:.3g} px high is below the {min_box_px:g} px the height cue needs")
    if y1 <= border_px - 0.5:
        return invalid(name, "box touches the top image border (height truncated)")
    if y2 >= intrinsics.height - 0.5 - border_px:
        return invalid(name, "box touches the bottom image border (height truncated)")
    H = float(height_m)
    if not (math.isfinite(H) and H > 0):
        return invalid(name, f"no usable class height (H={height_m})")
    f = float(intrinsics.fy)
    h_px = y2 - y1
    z_par = f * H / h_px
    rel_var = (SQRT2 * pixel_sigma / h_px) ** 2
    if log_var is not None:
        s = float(log_var)
        if not math.isfinite(s):
            return invalid(name, f"height head log-variance is not finite ({log_var})")
        s_geo = s + 2.0 * (math.log(f) - math.log(h_px))
        rel_var += math.exp(min(s_geo, 700.0)) / z_par ** 2
    else:
        sH = float(height_sigma_m)
        if not (math.isfinite(sH) and sH >= 0):
            return invalid(name, f"no usable class height σ (σ_H={height_sigma_m})")
        rel_var += (sH / H) ** 2
    z = z_par if not isinstance(camera, Camera) else _upright_depth(camera, x1, y1, x2, y2, H)
    if not math.isfinite(z):
        return invalid(name, "box is not the image of an upright object for this camera pose")
    return _laplace(name, z, z * math.sqrt(rel_var))


def _upright_depth(camera: Camera, x1: float, y1: float, x2: float, y2: float, H: float) -> float:
    """Planar depth t·d_z of the base B = C + t·d (d: ray through the bottom centre) such that
    B + H·up projects onto the top row: t·(d_y − y_top·d_z) = H·(y_top·up_z − up_y) in
    normalised camera coordinates."""
    u = 0.5 * (x1 + x2)
    xy = camera.normalised(np.array([[u, y2], [u, y1]]))
    d = np.array([xy[0, 0], xy[0, 1], 1.0])
    up = camera.pose.R_cw[2, :]
    yt = xy[1, 1]
    denom = d[1] - yt * d[2]
    if not abs(denom) > 1e-12:
        return math.nan
    t = H * (yt * up[2] - up[1]) / denom
    return float(t) if t > 0 else math.nan


def _planar_depth(camera: Camera, points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    c = camera.pose.centre if origin is None else origin
    return (np.asarray(points, dtype=float) - c) @ camera.pose.R_cw[:, 2]


def ground_contacts(boxes, camera: Camera, ground, ground_sigma_m: float = GROUND_SIGMA_M
                    ) -> list[tuple[np.ndarray, float] | None]:
    """Per box, what ``ground_cue`` reads from the ground model: the planar depths where the rays
    through the box's bottom centre (½ px above its bottom edge, at it, ½ px below) meet
    ``ground``, and the depth at the contact were the ground ``ground_sigma_m`` lower. One ray
    cast for a frame's boxes: three rays a box cost more in numpy calls than in arithmetic. On a
    plane the figures are one box at a time's; on a DEM (``HeightmapGround``) the rays are
    bisected together until all are within its 0.5 mm, so a hit may move by up to that. None per box without a ground model; a box that is not four
    numbers casts NaN rays (``ground_cue`` refuses it by ``check_box`` before reading them)."""
    if ground is None or len(boxes) == 0:
        return [None] * len(boxes)
    uv = np.empty((3 * len(boxes), 2))
    for i, box in enumerate(boxes):
        try:
            x1, _, x2, y2 = _box(box)
        except (TypeError, ValueError):
            x1 = x2 = y2 = math.nan
        u = 0.5 * (x1 + x2)
        uv[3 * i:3 * i + 3] = [[u, y2 - 0.5], [u, y2], [u, y2 + 0.5]]
    origin, dirs = camera.rays(uv)
    z = _planar_depth(camera, ground.intersect(origin, dirs))
    raised = origin + np.array([0.0, 0.0, float(ground_sigma_m)])
    low = ground.intersect(raised, dirs[1::3])
    # one row at a time: a one-row product is a dot, whose rounding a many-row one need not share
    return [(z[3 * i:3 * i + 3], float(_planar_depth(camera, low[i:i + 1], raised)[0]))
            for i in range(len(boxes))]


def ground_cue(box, camera: Camera, ground, *, bottom_occluded: bool = False,
               pixel_sigma: float = PIXEL_SIGMA, ground_sigma_m: float = GROUND_SIGMA_M,
               contact_offset_m: float = 0.0, contact_offset_sigma_m: float = 0.0,
               min_box_px: float = MIN_ANY_BOX_PX, border_px: float = BORDER_PX,
               contact: tuple[np.ndarray, float] | None = None) -> Cue:
    """Ground-contact depth: planar depth where the ray through the box's bottom centre meets
    ``ground`` (a PlaneGround or HeightmapGround, site frame), plus ``contact_offset_m``.

    σ² = (dz/dv · pixel_sigma)² + (depth change for a ground ``ground_sigma_m`` lower)² +
    contact_offset_sigma_m²; dz/dv is taken by central difference at the contact pixel, so the
    cue widens on its own as the contact approaches the horizon. Invalid when the bottom is
    occluded or truncated by the border, or the ray (or its ±½ px neighbours) misses the ground.
    ``contact``: this box's entry of ``ground_contacts`` (same camera, ground and
    ``ground_sigma_m``), when the caller cast the frame's rays together.
    """
    name = "ground"
    if ground is None:
        return invalid(name, "no ground model")
    if bottom_occluded:
        return invalid(name, "bottom of the object is occluded")
    k = camera.intrinsics
    why = check_box(box, (k.width, k.height), min_box_px)
    if why:
        return invalid(name, why)
    x1, y1, x2, y2 = _box(box)
    if y2 >= k.height - 0.5 - border_px:
        return invalid(name, "box touches the bottom image border (ground contact not visible)")
    if contact is None:
        contact = ground_contacts([box], camera, ground, ground_sigma_m)[0]
    z, z_low = contact
    zs = z.tolist()
    if not math.isfinite(zs[1]):
        return invalid(name, "ray through the box bottom misses the ground (at or above the horizon)")
    if zs[1] <= 0:
        return invalid(name, "ground hit lies behind the camera")
    if not all(math.isfinite(v) and v > 0 for v in zs):
        return invalid(name, "box bottom at the horizon: ground contact is ill-conditioned")
    dz_dv = z[2] - z[0]
    dz_ground = abs(z_low - z[1]) if np.isfinite(z_low) else abs(z[1])
    var = (dz_dv * pixel_sigma) ** 2 + dz_ground ** 2 + float(contact_offset_sigma_m) ** 2
    return _laplace(name, float(z[1]) + float(contact_offset_m), math.sqrt(var))


def network_cue(depth, *, anchor_residual: float = 0.05, dsf: DistanceSensitivity = DEFAULT_DSF,
                min_pixels: int = MIN_NETWORK_PIXELS, rel_floor: float = 0.02) -> Cue:
    """Network depth: median of the object's foreground metric depths (any shape; non-finite and
    non-positive values ignored).

    Relative σ = √(max(anchor_residual, rel_floor)² + se²) · DSF(z), where se is the median's
    standard error from the spread of the foreground depths; ``anchor_residual`` is the anchoring
    fit's robust relative residual (AnchorResult.residual).
    """
    name = "network"
    if depth is None:
        return invalid(name, "no depth map")
    d = np.ascontiguousarray(np.asarray(depth, dtype=float).ravel())
    if d.size == 0:
        return invalid(name, "no foreground pixels")
    n, z, mad = _median_mad(d)
    if n < max(1, int(min_pixels)):
        return invalid(name, f"only {n} finite foreground depths (need {int(min_pixels)})")
    r = float(anchor_residual)
    if not (math.isfinite(r) and r >= 0):
        return invalid(name, f"anchor residual is not usable ({anchor_residual})")
    mad *= 1.4826
    se = 1.2533 * mad / math.sqrt(n) / z
    rel = math.hypot(max(r, rel_floor), se) * dsf.factor(z)
    return _laplace(name, z, z * rel)


@njit(cache=True, nogil=True)
def _median_mad(d):
    """(how many of ``d`` are finite and positive, their median, their median absolute
    deviation from it): the network cue's statistics in one compiled call."""
    keep = np.empty(d.size)
    n = 0
    for v in d:
        if np.isfinite(v) and v > 0:
            keep[n] = v
            n += 1
    if n == 0:
        return 0, np.nan, np.nan
    z = middle(keep, n, n // 2, n % 2 == 0)
    for i in range(n):
        keep[i] = abs(keep[i] - z)
    return n, z, middle(keep, n, n // 2, n % 2 == 0)


@dataclass(frozen=True)
class GcdrResult:
    """Fused depth ``z`` (m) and its σ (Gaussian-equivalent std of the fused Laplace, m), every
    cue by name, the names fused, and the dropped ones with their reasons. z and σ are NaN with
    ``reason`` set when no cue survives. ``truncated``: the image sides that cut the box (its
    cues were chosen and σ grown for it); ``conflict``: why the cues disagree beyond reason
    (CONFLICT_RATIO), "" when they do not."""

    z: float
    sigma: float
    cues: dict[str, Cue]
    used: list[str]
    dropped: dict[str, str]
    reason: str = ""
    truncated: tuple[str, ...] = ()
    conflict: str = ""

    @property
    def ok(self) -> bool:
        return math.isfinite(self.z)

    @property
    def b(self) -> float:
        return self.sigma / SQRT2

    def as_dict(self) -> dict:
        return {"z": finite_or_none(self.z), "sigma": finite_or_none(self.sigma), "used": list(self.used),
                "dropped": dict(self.dropped), "reason": self.reason,
                "truncated": list(self.truncated), "conflict": self.conflict or None,
                "cues": {k: c.as_dict() for k, c in self.cues.items()}}


def _combine(cues: list[Cue]) -> tuple[float, float, float]:
    """(inverse-variance mean, its variance, the weighted squared spread) of one to three cues,
    in Python floats: numpy's call overhead was most of fusion's cost."""
    if len(cues) == 1:              # what the sums below give for one cue, without them
        c = cues[0]
        w = 1.0 / c.variance
        zf = (w * c.z) / w
        return zf, 1.0 / w, w * (c.z - zf) ** 2
    w = [1.0 / c.variance for c in cues]
    total = math.fsum(w)
    zf = math.fsum(wi * c.z for wi, c in zip(w, cues)) / total
    return zf, 1.0 / total, math.fsum(wi * (c.z - zf) ** 2 for wi, c in zip(w, cues))


def fuse(cues: Iterable[Cue] | Mapping[str, Cue], *, reject_sigma: float = REJECT_SIGMA,
         inflate: bool = True) -> GcdrResult:
    """Inverse-variance fusion with 3σ outlier rejection.

    Each valid cue is compared with the inverse-variance consensus of the others, in units of
    √(var_cue + var_consensus); while the worst exceeds ``reject_sigma`` it is dropped (of two
    cues, which disagree symmetrically, the less certain one goes). With ``inflate`` the fused
    variance is scaled by χ²/dof of the survivors when that exceeds 1, so cues that disagree
    within the rejection limit widen σ instead of narrowing it.
    """
    items = list(cues.values()) if isinstance(cues, Mapping) else list(cues)
    by_name: dict[str, Cue] = {}
    for c in items:
        by_name[c.name] = c
    dropped: dict[str, str] = {}
    active: list[Cue] = []
    for c in by_name.values():
        if not c.valid:
            dropped[c.name] = c.reason or "invalid"
        elif not (math.isfinite(c.z) and math.isfinite(c.b) and c.z > 0 and c.b > 0):
            dropped[c.name] = f"non-finite or non-positive cue (z={c.z}, b={c.b})"
        else:
            active.append(c)
    while len(active) >= 2:
        scores = []
        for i, c in enumerate(active):
            others = active[:i] + active[i + 1:]
            zo, vo, _ = _combine(others)
            scores.append((abs(c.z - zo) / math.sqrt(c.variance + vo), c.variance, i, zo))
        worst = max(s[0] for s in scores)
        if worst <= reject_sigma:
            break
        tied = [s for s in scores if s[0] >= worst * (1 - 1e-9)]
        dev, _, i, zo = max(tied, key=lambda s: s[1])
        bad = active.pop(i)
        dropped[bad.name] = (f"disagrees with {'+'.join(c.name for c in active)} "
                             f"({bad.z:.3g} m vs {zo:.3g} m) by {dev:.1f}σ > {reject_sigma:g}σ")
    if not active:
        return GcdrResult(math.nan, math.nan, by_name, [], dropped, "no valid depth cue")
    z, var, chi2 = _combine(active)
    dof = len(active) - 1
    if inflate and dof > 0 and chi2 > dof:
        var *= chi2 / dof
    return GcdrResult(z, math.sqrt(var), by_name, [c.name for c in active], dropped)


def refine(box, camera: Camera, *, prior: ClassPrior | None = None, ground=None,
           height_head: tuple[float, float] | None = None, fg_depth=None,
           anchor_residual: float = 0.05, bottom_occluded: bool = False,
           dsf: DistanceSensitivity = DEFAULT_DSF, edge_sigma: BoxEdgeSigma = LABEL_EDGE_SIGMA,
           ground_sigma_m: float = GROUND_SIGMA_M, reject_sigma: float = REJECT_SIGMA,
           network_rel_floor: float = 0.02, ground_contact: tuple[np.ndarray, float] | None = None,
           bottom_edge_sigma: BoxEdgeSigma | None = None) -> GcdrResult:
    """All three cues of one detection and their fusion.

    ``height_head`` = (H, log σ_H²) from a detector's 3D-height head takes precedence over the
    class height; ``fg_depth`` are the foreground metric depths from lifting (None: no depth
    model); ``edge_sigma``: the σ of the box's edges (the detector's, or a labelled box's);
    ``bottom_edge_sigma``: the bottom edge's alone, where it was read again (pipeline/box_edge.py)
    and the ground cue stands on it (None: ``edge_sigma``); ``ground_contact``: the box's
    ``ground_contacts`` entry, when the caller cast the frame's rays together. A box that is unusable as such gives z = NaN with the reason."""
    prior = prior or ClassPrior()
    k = camera.intrinsics
    why = check_box(box, (k.width, k.height), MIN_ANY_BOX_PX)
    if why:
        cues = {n: invalid(n, why) for n in ("height", "ground", "network")}
        return GcdrResult(math.nan, math.nan, cues, [], {n: why for n in cues},
                          f"object skipped: {why}")
    x1, y1, x2, y2 = _box(box)
    pixel_sigma = edge_sigma.px(y2 - y1)
    if height_head is not None:
        h = height_cue(box, camera, height_head[0], log_var=height_head[1],
                       enabled=prior.height_prior, pixel_sigma=pixel_sigma)
    else:
        h = height_cue(box, camera, prior.height_m, prior.height_sigma_m,
                       enabled=prior.height_prior, pixel_sigma=pixel_sigma)
    if prior.ground_contact:
        bottom_sigma = pixel_sigma if bottom_edge_sigma is None else bottom_edge_sigma.px(y2 - y1)
        g = ground_cue(box, camera, ground, bottom_occluded=bottom_occluded, pixel_sigma=bottom_sigma,
                       ground_sigma_m=ground_sigma_m, contact_offset_m=prior.contact_offset_m,
                       contact_offset_sigma_m=prior.contact_offset_sigma_m, contact=ground_contact)
    else:
        g = invalid("ground", "an airborne class has no ground contact")
    n = network_cue(fg_depth, anchor_residual=anchor_residual, dsf=dsf, rel_floor=network_rel_floor)
    result = fuse([h, g, n], reject_sigma=reject_sigma)
    return _guard(result, truncated_sides(box, (k.width, k.height)))


def _guard(result: GcdrResult, sides: tuple[str, ...]) -> GcdrResult:
    """Truncation and gross cue conflict on a fused result.

    A truncated box has already lost the cues it cannot use (height when the top or bottom is
    cut, ground contact when the bottom is); what is left is widened by TRUNCATION_REL_SIGMA per
    cut side. Valid cues more than CONFLICT_RATIO apart mark the result ``conflict``."""
    valid = [c for c in result.cues.values() if c.valid and math.isfinite(c.z) and c.z > 0]
    conflict = ""
    if len(valid) >= 2:
        lo, hi = min(valid, key=lambda c: c.z), max(valid, key=lambda c: c.z)
        if hi.z > CONFLICT_RATIO * lo.z:
            conflict = (f"cues disagree beyond reason: {hi.name} {hi.z:.3g} m vs {lo.name} {lo.z:.3g} m "
                        f"(ratio > {CONFLICT_RATIO:g})")
    r = result
    if not r.ok:
        return GcdrResult(r.z, r.sigma, r.cues, r.used, r.dropped,
                          r.reason + (f" (box cut by the {'/'.join(sides)} image border)" if sides else ""),
                          sides, r.conflict)
    sigma = r.sigma
    if sides:
        sigma = math.hypot(sigma, TRUNCATION_REL_SIGMA * len(sides) * r.z)
    return GcdrResult(r.z, sigma, r.cues, r.used, r.dropped, r.reason, sides, conflict)


def rescale_points(points, fused_depth: float, camera: Camera | None = None
                   ) -> tuple[np.ndarray, float]:
    """Move points along their rays so their median planar depth equals ``fused_depth``.

    ``points`` (N, 3) are camera-frame when ``camera`` is None, else site-frame (rays from the
    camera centre). Returns (points, scale); scale is NaN and the points come back unchanged when
    there is nothing to scale (no finite point in front of the camera, or a non-finite target)."""
    p = np.array(points, dtype=float).reshape(-1, 3)
    origin = np.zeros(3) if camera is None else camera.pose.centre
    axis = np.array([0.0, 0.0, 1.0]) if camera is None else np.ascontiguousarray(camera.pose.R_cw[:, 2])
    target = float(fused_depth)
    if not (math.isfinite(target) and target > 0):
        return p, math.nan
    out, scale = _rescale(p, origin, axis, target)
    return (p, math.nan) if math.isnan(scale) else (out, scale)


@njit(cache=True, nogil=True)
def _rescale(p, origin, axis, target):
    """``rescale_points``' arithmetic in one pass (the points, and the scale; NaN with no
    finite point in front of the camera): in numpy it was a dozen calls an object."""
    n = p.shape[0]
    ok = np.empty(n)
    m = 0
    for i in range(n):
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        d = (x - origin[0]) * axis[0] + (y - origin[1]) * axis[1] + (z - origin[2]) * axis[2]
        if np.isfinite(d) and d > 0 and np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
            ok[m] = d
            m += 1
    if m == 0:
        return p, np.nan
    scale = target / np.median(ok[:m])
    out = np.empty_like(p)
    for i in range(n):
        for j in range(3):
            out[i, j] = origin[j] + scale * (p[i, j] - origin[j])
    return out, scale


FAR_TAIL_SPAN = 3.0
"""How far behind the fused depth an object's points may lie, in units of the object's larger
box side at that depth: a boom leaning away from the camera reaches about as deep as
it rises, so real points stay inside; pixels of thin parts seen against the sky, which a depth
network pulls towards the sky by tens to hundreds of metres, do not. Chosen on crane_breach
frames 180-460 with the v0.2 models: at 1.5, 20 % of matched frames read more than 50 % too far
from the wire (real boom points pulled in); at 3.0 none do, 7 % read 20-50 % too far, median
error 53 %; without the gate 3 % read more than 50 % too far and the median error is 73 %. (The bound
then also added 3σ of the fused depth; that term went when σ was measured, docs/evaluation.md.)"""


NEAR_TAIL_SPAN: float | None = None
"""The same bound in front of the fused depth (None: the near side is not gated)."""


def gate_far_tail(points, fused_depth: float, box, camera: Camera,
                  span: float = FAR_TAIL_SPAN, near_span: float | None = NEAR_TAIL_SPAN,
                  max_behind_m: float = math.inf) -> tuple[np.ndarray, int]:
    """Site-frame ``points`` whose planar depth lies more than ``span`` × (the box's larger side
    in metres at ``fused_depth``), or more than ``max_behind_m``, behind ``fused_depth`` are moved
    along their rays to ``fused_depth``: their pixel is the object's, their depth is not.
    ``max_behind_m`` is what the class can physically reach behind its visible surface (an
    articulated machine: its reach from the pivot and its footprint); a tall box alone would
    allow a crane's boom pixels to lie 50 m behind it, where the network's smear of a boom seen
    against the sky puts them, and the line the camera looks along comes near. The points have already
    been scaled so that their median depth is ``fused_depth`` (rescale_points), so how far they may
    reach behind it is the object's extent, not the fused depth's σ: with σ in the bound, an honest
    (larger) σ let the network's smear back in. Only the far side is
    gated: that is where a depth network smears thin parts (towards the sky), while a boom
    pointing at the camera is real structure in front; gating the near side as well changed
    crane_breach's error by 2 points only. Returns the points and how many were moved."""
    p = np.array(points, dtype=float).reshape(-1, 3)
    z = float(fused_depth)
    if len(p) == 0 or not (math.isfinite(z) and z > 0):
        return p, 0
    x1, y1, x2, y2 = (float(v) for v in box)
    k = camera.intrinsics
    side = max((x2 - x1) / k.fx, (y2 - y1) / k.fy) * z
    limit = z + min(span * side, float(max_behind_m))
    near_limit = -math.inf if near_span is None else z - near_span * side
    moved = _gate(p, camera.pose.centre, np.ascontiguousarray(camera.pose.R_cw[:, 2]), z, limit, near_limit)
    return p, moved


@njit(cache=True, nogil=True)
def _gate(p, origin, axis, z, limit, near_limit):
    """``gate_far_tail``'s move, in place on ``p``: each point whose planar depth lies beyond
    ``limit`` (or in front, between 0 and ``near_limit``) goes along its ray to depth ``z``.
    Returns how many moved."""
    moved = 0
    for i in range(p.shape[0]):
        d = (p[i, 0] - origin[0]) * axis[0] + (p[i, 1] - origin[1]) * axis[1] + (p[i, 2] - origin[2]) * axis[2]
        if np.isfinite(d) and (d > limit or (d > 0 and d < near_limit)):
            f = z / d
            for j in range(3):
                p[i, j] = origin[j] + (p[i, j] - origin[j]) * f
            moved += 1
    return moved


def bound_to_reach(points, origin, pivot, radius_m: float) -> tuple[np.ndarray, int]:
    """Move site-frame ``points`` along their rays from ``origin`` (the camera centre) into the
    sphere of ``radius_m`` about ``pivot``: an articulated machine's working parts cannot lie
    farther from its slewing centre than its reach, in front of it as well as behind, so a
    pixel's depth is taken where its ray meets that envelope (its near or far side, whichever
    the network's depth overshot), or where the ray passes closest to the pivot when it misses
    the envelope. The pixel stays the object's; only how far along its ray it lies changes.
    Unlike a planar bound this is tight where the parts are high: a boom-tip pixel 25 m above
    the pivot of a 33 m boom can lie only about ±22 m either side of it, not 36 m behind.
    Returns the points and how many moved."""
    p = np.array(points, dtype=float).reshape(-1, 3)
    r = float(radius_m)
    c = np.asarray(pivot, dtype=float).reshape(3)
    if len(p) == 0 or not (math.isfinite(r) and r > 0 and math.isfinite(c[0] + c[1] + c[2])):
        return p, 0
    moved = _into_sphere(p, np.asarray(origin, dtype=float).reshape(3), c, r)
    return p, moved


@njit(cache=True, nogil=True)
def _into_sphere(p, o, c, r):
    """``bound_to_reach``'s move, in place on ``p``. Returns how many moved."""
    moved = 0
    oc0, oc1, oc2 = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    r2 = r * r
    k = oc0 * oc0 + oc1 * oc1 + oc2 * oc2 - r2
    for i in range(p.shape[0]):
        e0, e1, e2 = p[i, 0] - c[0], p[i, 1] - c[1], p[i, 2] - c[2]
        if e0 * e0 + e1 * e1 + e2 * e2 <= r2:       # inside already: most points
            continue
        d0, d1, d2 = p[i, 0] - o[0], p[i, 1] - o[1], p[i, 2] - o[2]
        t = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if not (np.isfinite(t) and t > 0):
            continue
        d0, d1, d2 = d0 / t, d1 / t, d2 / t
        b = d0 * oc0 + d1 * oc1 + d2 * oc2
        disc = b * b - k
        if disc >= 0:
            s = math.sqrt(disc)
            lo, hi = -b - s, -b + s
            target = min(max(t, lo), hi)
        else:
            target = -b
        if target <= 0 or target == t:
            continue
        p[i, 0], p[i, 1], p[i, 2] = o[0] + d0 * target, o[1] + d1 * target, o[2] + d2 * target
        moved += 1
    return moved


SLEW_PLANE_STEP_DEG = 2.0
SLEW_PLANE_MIN_INCIDENCE_DEG = 15.0
SLEW_PLANE_LOSS_CAP = 0.1
SLEW_PLANE_ABOVE_PIVOT_M = 1.5
"""The vertical-plane fit of an articulated machine's working parts (``snap_to_slewing_plane``):
azimuths tried every 2°; a ray meeting the plane at less than 15° keeps its point (the plane
says little about where along it); each point's log-depth residual counts at most 0.1 (10 %),
so the smeared tail of a boom cannot outvote the rest; points more than 1.5 m above the pivot
(above a cab or a carrier's deck) are the working parts. Not fitted: round figures set before
the fit was measured. Off by default (``models.slewing_plane``, docs/evaluation.md)."""


def snap_to_slewing_plane(points, origin, pivot, above_m: float, radius_m: float
                          ) -> tuple[np.ndarray, int, float]:
    """Move the working-part points of an articulated machine (those more than ``above_m``
    above its ``pivot``) along their rays onto one vertical plane through the pivot: a boom, its
    jib, the load line, an excavator's arm and bucket all lie in the vertical plane of the
    slewing centre. The plane's azimuth is the one whose ray intersections agree best with the
    points' own depths (a capped log-depth loss: robust to the network's smear); a point whose
    ray meets the plane at a grazing angle, behind the camera, or outside ``radius_m`` of the
    pivot keeps its place. Returns the points, how many moved and the azimuth (deg, NaN when
    fewer than 8 points qualify)."""
    p = np.array(points, dtype=float).reshape(-1, 3)
    o = np.asarray(origin, dtype=float).reshape(3)
    c = np.asarray(pivot, dtype=float).reshape(3)
    if len(p) == 0 or not (np.all(np.isfinite(c)) and math.isfinite(above_m)):
        return p, 0, math.nan
    sel = np.flatnonzero(np.all(np.isfinite(p), axis=1) & (p[:, 2] > c[2] + float(above_m)))
    if len(sel) < 8:
        return p, 0, math.nan
    d = p[sel] - o
    t = np.linalg.norm(d, axis=1)
    d = np.ascontiguousarray(d / t[:, None])
    az = np.deg2rad(np.arange(0.0, 180.0, SLEW_PLANE_STEP_DEG))
    loss = _slew_plane_losses(d, t, o, c, az, float(radius_m),
                              math.sin(math.radians(SLEW_PLANE_MIN_INCIDENCE_DEG)), SLEW_PLANE_LOSS_CAP)
    best = int(np.argmin(loss))
    n = np.array([-math.sin(az[best]), math.cos(az[best]), 0.0])
    dn = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = float((c - o) @ n) / dn
        oc = o - c
        hit2 = float(oc @ oc) + 2.0 * s * (d @ oc) + s * s
        move = ((np.abs(dn) > math.sin(math.radians(SLEW_PLANE_MIN_INCIDENCE_DEG))) & (s > 0)
                & (hit2 <= float(radius_m) ** 2))
    p[sel[move]] = o + d[move] * s[move][:, None]
    return p, int(move.sum()), float(np.rad2deg(az[best]))


@njit(cache=True, nogil=True)
def _slew_plane_losses(d, t, o, c, az, radius, min_sin, cap):
    """Each azimuth's summed capped log-depth loss of ``snap_to_slewing_plane`` (unit rays ``d``,
    depths ``t`` along them from ``o``; the plane through ``c``): one compiled pass instead of a
    (points x azimuths x 3) array, which cost 6-23 ms an object in numpy (issue 14)."""
    oc0, oc1, oc2 = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    oc2sum = oc0 * oc0 + oc1 * oc1 + oc2 * oc2
    r2 = radius * radius
    out = np.empty(az.shape[0])
    for a in range(az.shape[0]):
        nx, ny = -math.sin(az[a]), math.cos(az[a])
        num = -(oc0 * nx + oc1 * ny)
        total = 0.0
        for i in range(d.shape[0]):
            dn = d[i, 0] * nx + d[i, 1] * ny
            r = cap
            if abs(dn) > min_sin:
                s = num / dn
                if s > 0:
                    b = d[i, 0] * oc0 + d[i, 1] * oc1 + d[i, 2] * oc2
                    if oc2sum + 2.0 * s * b + s * s <= r2:
                        r = min(abs(math.log(s / t[i])), cap)
            total += r
        out[a] = total
    return out


RIGID_EXTENT_FACTOR = 1.5
"""A rigid object of known height H (a class with a height prior: car, person) reaches at most
this many H in depth either side of its fused depth: a car is about three times as long as it is
high (1.5 m high, 4.5 m long: ±2.25 m), and a person (±2.6 m) is far thinner than that. Set from
the objects' proportions, not fitted on recordings."""


def bound_rigid_depth(points, fused_depth: float, half_extent_m: float, camera: Camera
                      ) -> tuple[np.ndarray, int]:
    """Clamp site-frame ``points`` along their rays to planar depths within ``half_extent_m`` of
    ``fused_depth``: the network's per-pixel scatter on a small rigid object (tens of metres at
    80 m) cannot make it longer than it is. Returns the points and how many were moved."""
    p = np.array(points, dtype=float).reshape(-1, 3)
    z, e = float(fused_depth), float(half_extent_m)
    if len(p) == 0 or not (math.isfinite(z) and z > 0 and math.isfinite(e) and e > 0):
        return p, 0
    depth = _planar_depth(camera, p)
    ok = np.isfinite(depth) & (depth > 0)
    target = np.clip(depth, max(z - e, 0.1 * z), z + e)
    move = ok & (target != depth)
    if move.any():
        origin = camera.pose.centre
        p[move] = origin + (p[move] - origin) * (target[move] / depth[move])[:, None]
    return p, int(move.sum())


def rescale_depth(depth, fused_depth: float) -> tuple[np.ndarray, float]:
    """The same for pixels with depths (uv stay): depths scaled so their median is fused_depth."""
    d = np.array(depth, dtype=float)
    ok = np.isfinite(d) & (d > 0)
    target = float(fused_depth)
    if not ok.any() or not (math.isfinite(target) and target > 0):
        return d, math.nan
    scale = target / float(np.median(d[ok]))
    return d * scale, scale
