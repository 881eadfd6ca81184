"""Camera extrinsics from surveyed landmarks: image <-> site point pairs solved by PnP.

Landmarks on a span (tower feet, cross-arm tips, insulator attachment points) lie 50-300 m from
the camera, seen through a lens of 40-70 degrees: PnP is ill-conditioned there, so several
solvers start the search, the best after RANSAC and Levenberg-Marquardt refinement is kept, and
the result carries the reprojection residuals and the pose uncertainty they imply. Bad input is
refused with a reason an operator can act on, never turned into a silently wrong pose.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from .camera import Camera, Intrinsics, Pose

METHOD = "solvePnPRansac+LM"
MIN_POINTS = 4
RECOMMENDED_POINTS = 6
DUPLICATE_SITE_M = 0.01
COLLINEAR_RATIO = 0.01
POORLY_CONSTRAINED_M = 0.5
_REFINE_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)


class CalibrationRefused(ValueError):
    """The landmarks cannot give a trustworthy pose. ``reason`` says why; ``result`` holds the
    solved (but rejected) pose and residuals when the refusal came after solving."""

    def __init__(self, reason: str, result: "CalibrationResult | None" = None):
        super().__init__(reason)
        self.reason = reason
        self.result = result


@dataclass(frozen=True)
class CalibrationResult:
    """A solved pose with its per-point evidence.

    ``residuals_px`` and ``reprojected_uv`` cover every input point, outliers included;
    ``rms_px`` is over the inliers only. The sigmas are 1-sigma uncertainties of the pose from the
    residual spread and the landmark geometry (position in site axes, angles as yaw/pitch/roll).
    """

    pose: Pose
    rms_px: float
    residuals_px: np.ndarray
    inliers: np.ndarray
    reprojected_uv: np.ndarray
    names: tuple[str, ...]
    position_sigma_m: np.ndarray
    angle_sigma_deg: np.ndarray
    method: str = METHOD
    warnings: tuple[str, ...] = field(default=())

    @property
    def n_points(self) -> int:
        return len(self.residuals_px)

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    def worst(self, count: int = 3) -> list[tuple[str, float]]:
        """The ``count`` inliers with the largest residuals (those that raise the RMS), largest
        first."""
        idx = np.flatnonzero(self.inliers)
        order = idx[np.argsort(-self.residuals_px[idx])][:count]
        return [(self.names[i], float(self.residuals_px[i])) for i in order]


def solve_pose(image_points: np.ndarray, site_points: np.ndarray, intrinsics: Intrinsics, *,
               ransac_px: float = 4.0, max_rms_px: float = 2.0,
               names: Sequence[str] | None = None) -> CalibrationResult:
    """Camera pose in the site frame from N >= 4 pixel (N, 2) <-> site point (N, 3) pairs.

    Points farther than ``ransac_px`` from the consensus pose are outliers; the pose is refused
    when fewer than 4 points agree or the inlier RMS exceeds ``max_rms_px``. ``names`` label the
    points in messages (default "#1", "#2", ...).
    """
    uv = np.ascontiguousarray(image_points, dtype=float)
    xyz = np.ascontiguousarray(site_points, dtype=float)
    if uv.ndim != 2 or uv.shape[1] != 2 or xyz.ndim != 2 or xyz.shape[1] != 3:
        raise CalibrationRefused(f"expected image points (N, 2) and site points (N, 3), got "
                                 f"{uv.shape} and {xyz.shape}")
    if len(uv) != len(xyz):
        raise CalibrationRefused(f"{len(uv)} image points but {len(xyz)} site points")
    n = len(uv)
    labels = tuple(names) if names is not None else tuple(f"#{i + 1}" for i in range(n))
    if len(labels) != n:
        raise CalibrationRefused(f"{len(labels)} names for {n} points")
    if not (ransac_px > 0 and max_rms_px > 0):
        raise ValueError(f"ransac_px and max_rms_px must be positive, got {ransac_px}, {max_rms_px}")
    _check_input(uv, xyz, labels, intrinsics)

    candidates = _candidate_poses(uv, xyz, intrinsics, ransac_px)
    best = None
    for rvec, tvec in candidates:
        refined = _refine(uv, xyz, intrinsics, rvec, tvec, ransac_px)
        if refined is None:
            continue
        key = (-int(refined[2].sum()), refined[3])
        if best is None or key < best[0]:
            best = (key, refined)
    if best is None:
        raise CalibrationRefused(
            f"fewer than {MIN_POINTS} of the {n} points agree on one camera pose within "
            f"{ransac_px:g} px: check that each image point belongs to its site point "
            f"(names, order, units) and that the intrinsics match this camera")
    rvec, tvec, inliers, rms = best[1]
    result = _result(uv, xyz, intrinsics, rvec, tvec, inliers, rms, labels)
    if rms > max_rms_px:
        worst = ", ".join(f"{name} {r:.1f} px" for name, r in result.worst())
        raise CalibrationRefused(
            f"reprojection RMS {rms:.2f} px exceeds the limit of {max_rms_px:g} px over "
            f"{result.n_inliers} inliers; worst points: {worst}"
            + (f" ({result.n_points - result.n_inliers} outliers left out)"
               if result.n_inliers < result.n_points else ""), result)
    return result


def _check_input(uv: np.ndarray, xyz: np.ndarray, names: tuple[str, ...],
                 intrinsics: Intrinsics) -> None:
    n = len(uv)
    if n < MIN_POINTS:
        raise CalibrationRefused(f"{n} point(s) given, at least {MIN_POINTS} needed "
                                 f"({RECOMMENDED_POINTS} or more recommended)")
    bad = [names[i] for i in range(n) if not (np.all(np.isfinite(uv[i])) and np.all(np.isfinite(xyz[i])))]
    if bad:
        raise CalibrationRefused("non-finite coordinates (NaN or infinity) at " + ", ".join(bad))
    d = np.linalg.norm(xyz[:, None, :] - xyz[None, :, :], axis=2)
    i, j = np.nonzero(np.triu(d < DUPLICATE_SITE_M, k=1))
    if len(i):
        pairs = ", ".join(f"{names[a]} = {names[b]}" for a, b in zip(i[:5], j[:5]))
        raise CalibrationRefused(f"duplicate site points (closer than {DUPLICATE_SITE_M * 100:g} cm): "
                                 f"{pairs}; each landmark must appear once")
    for pts, unit, what in ((xyz, "m", "site"), (uv, "px", "image")):
        s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False) / np.sqrt(n)
        if s[1] <= COLLINEAR_RATIO * s[0]:
            raise CalibrationRefused(
                f"the {what} points lie (nearly) on one line ({s[1]:.3g} {unit} RMS off the line "
                f"against {s[0]:.3g} {unit} along it): add landmarks away from that line, e.g. "
                f"tower feet and cross-arm tips of both towers")
    w, h = intrinsics.width, intrinsics.height
    outside = [f"{names[i]} ({uv[i, 0]:g}, {uv[i, 1]:g})" for i in range(n)
               if not (-0.5 <= uv[i, 0] <= w - 0.5 and -0.5 <= uv[i, 1] <= h - 0.5)]
    if outside:
        raise CalibrationRefused(f"image points outside the {w}x{h} image: " + ", ".join(outside)
                                 + "; pixel coordinates must come from a full-size frame")


def _candidate_poses(uv: np.ndarray, xyz: np.ndarray, intrinsics: Intrinsics,
                     ransac_px: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Starting poses from RANSAC and direct solvers, in the centred site frame's parameters
    converted back to the site frame (centring keeps large site coordinates well conditioned)."""
    centre = xyz.mean(axis=0)
    obj = xyz - centre
    K, dist = intrinsics.K, intrinsics.dist_array
    found: list[tuple[np.ndarray, np.ndarray]] = []
    for flag in (cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_ITERATIVE, cv2.SOLVEPNP_EPNP):
        try:
            ok, rvec, tvec, _ = cv2.solvePnPRansac(obj, uv, K, dist, iterationsCount=2000,
                                                   reprojectionError=ransac_px, confidence=0.999,
                                                   flags=flag)
        except cv2.error:
            ok = False
        if ok:
            found.append((rvec, tvec))
        try:
            ok, rvec, tvec = cv2.solvePnP(obj, uv, K, dist, flags=flag)
        except cv2.error:
            ok = False
        if ok:
            found.append((rvec, tvec))
    out = []
    for rvec, tvec in found:
        R, _ = cv2.Rodrigues(rvec)
        out.append((rvec.reshape(3), tvec.reshape(3) - R @ centre))
    return out


def _residuals(uv: np.ndarray, xyz: np.ndarray, intrinsics: Intrinsics, rvec: np.ndarray,
               tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(reprojected uv, residual px, depth) of every point; points behind the camera get inf."""
    proj, _ = cv2.projectPoints(xyz, rvec, tvec, intrinsics.K, intrinsics.dist_array)
    proj = proj.reshape(-1, 2)
    R, _ = cv2.Rodrigues(rvec)
    depth = xyz @ R[2] + tvec[2]
    res = np.linalg.norm(proj - uv, axis=1)
    res[~(depth > 0) | ~np.isfinite(res)] = np.inf
    return proj, res, depth


def _refine(uv: np.ndarray, xyz: np.ndarray, intrinsics: Intrinsics, rvec: np.ndarray,
            tvec: np.ndarray, ransac_px: float):
    """LM on the inliers, re-deciding the inliers until they settle. Returns (rvec, tvec,
    inliers, rms) or None when fewer than 4 points agree."""
    centre = xyz.mean(axis=0)
    obj = xyz - centre
    K, dist = intrinsics.K, intrinsics.dist_array
    _, res, _ = _residuals(uv, xyz, intrinsics, rvec, tvec)
    inliers = res < ransac_px
    for _ in range(5):
        if inliers.sum() < MIN_POINTS:
            return None
        R, _ = cv2.Rodrigues(rvec)
        t_c = (tvec + R @ centre).reshape(3, 1)
        try:
            r_new, t_new = cv2.solvePnPRefineLM(obj[inliers], uv[inliers], K, dist,
                                                rvec.reshape(3, 1).copy(), t_c.copy(),
                                                criteria=_REFINE_CRITERIA)
        except cv2.error:
            return None
        R_new, _ = cv2.Rodrigues(r_new)
        rvec, tvec = r_new.reshape(3), t_new.reshape(3) - R_new @ centre
        _, res, _ = _residuals(uv, xyz, intrinsics, rvec, tvec)
        new_inliers = res < ransac_px
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
    if inliers.sum() < MIN_POINTS or not np.all(np.isfinite(res[inliers])):
        return None
    rms = float(np.sqrt(np.mean(res[inliers] ** 2)))
    return rvec, tvec, inliers, rms


def _pose_sigma(pose: Pose, intrinsics: Intrinsics, xyz: np.ndarray,
                rms_px: float) -> tuple[np.ndarray, np.ndarray]:
    """1-sigma of (position, yaw/pitch/roll) from the Gauss-Newton covariance
    sigma^2 (J^T J)^-1, sigma^2 estimated from the residuals with 2N - 6 degrees of freedom."""
    n = len(xyz)
    base, _ = Camera(intrinsics, pose).project(xyz)
    steps = (1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4)
    params = np.array([*pose.position, pose.yaw_deg, pose.pitch_deg, pose.roll_deg])
    cols = []
    for k, h in enumerate(steps):
        p = params.copy()
        p[k] += h
        moved, _ = Camera(intrinsics, Pose(tuple(p[:3]), p[3], p[4], p[5])).project(xyz)
        cols.append(((moved - base) / h).ravel())
    J = np.stack(cols, axis=1)
    dof = max(2 * n - 6, 1)
    var = (rms_px ** 2) * n / dof
    try:
        cov = np.linalg.inv(J.T @ J) * var
        sigma = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        sigma = np.full(6, np.inf)
    if not np.all(np.isfinite(sigma)):
        sigma = np.full(6, np.inf)
    return sigma[:3], sigma[3:]


def _result(uv, xyz, intrinsics, rvec, tvec, inliers, rms, names) -> CalibrationResult:
    proj, res, _ = _residuals(uv, xyz, intrinsics, rvec, tvec)
    pose = Pose.from_rvec_tvec(rvec, tvec)
    pos_sigma, ang_sigma = _pose_sigma(pose, intrinsics, xyz[inliers], rms)
    warnings = []
    n = len(uv)
    if n < RECOMMENDED_POINTS:
        warnings.append(f"only {n} landmarks: >= {RECOMMENDED_POINTS} recommended, spread over "
                        f"the image and in depth, so that one bad point shows up")
    outliers = np.flatnonzero(~inliers)
    if len(outliers):
        listed = ", ".join(f"{names[i]} ({res[i]:.1f} px)" for i in outliers)
        warnings.append(f"{len(outliers)} point(s) rejected as outliers: {listed}")
    if n - len(outliers) < RECOMMENDED_POINTS <= n:
        warnings.append(f"only {n - len(outliers)} inliers remain: >= {RECOMMENDED_POINTS} recommended")
    spread = float(np.linalg.norm(pos_sigma))
    if not spread <= POORLY_CONSTRAINED_M:
        warnings.append(f"camera position poorly constrained (1-sigma {spread:.2f} m): add "
                        f"landmarks nearer the camera and spread across the image")
    return CalibrationResult(pose=pose, rms_px=rms, residuals_px=res, inliers=inliers.copy(),
                             reprojected_uv=proj, names=names, position_sigma_m=pos_sigma,
                             angle_sigma_deg=ang_sigma, warnings=tuple(warnings))
