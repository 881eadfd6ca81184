"""Z-buffer rasteriser in numpy and OpenCV: triangles and thin 3-D lines seen by a site camera.

Triangles are projected with the camera's own lens model (vertices go through the OpenCV
distortion polynomial), then filled by vectorised edge functions: faces are grouped by the
power-of-two size of their pixel bounding box, every group is evaluated as one (faces x box
pixels) array, and the fragments are resolved against the z-buffer with ``np.minimum.at``.
Depth is interpolated as 1/z (perspective-correct planar depth, the camera-frame z).

Rendering directly in distorted pixel space, instead of rendering a pinhole image and remapping
it, keeps depth exact at every pixel centre: a nearest-neighbour remap of depth moves ground
pixels by up to half a pixel, which at 100 m on flat ground seen from 10 m is half a metre of
depth. Large faces are subdivided by their builders so that the distortion inside one face stays
far below a pixel.

Thin members and wires are 3-D segments with a physical width. They are drawn with
``cv2.line(LINE_AA)`` on a coverage layer whose value is the sub-pixel coverage (projected
width, floored at ``min_alpha`` so a wire at 400 m stays faintly visible, as on real footage)
plus colour and depth layers drawn far to near, and composited with a depth test against the
z-buffer. Where a line covers at least half a pixel it also writes depth and id.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.camera import Camera

from .mesh import Lines, Mesh

_MAX_FRAGS = 1 << 21
_BIG = 64 * 64
_SHIFT = 4
_SCALE = float(1 << _SHIFT)


@dataclass
class Light:
    """Sun (direction towards the sun, colour) and sky ambient; ``headlight`` > 0 adds an
    illuminator at the camera (night IR) whose strength is the irradiance at ``headlight_ref_m``."""

    sun_dir: np.ndarray = field(default_factory=lambda: np.array([0.3, -0.6, 0.74]))
    sun_rgb: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.96, 0.88]))
    ambient_rgb: np.ndarray = field(default_factory=lambda: np.array([0.36, 0.40, 0.48]))
    headlight: float = 0.0
    headlight_ref_m: float = 40.0

    def __post_init__(self) -> None:
        d = np.asarray(self.sun_dir, float)
        self.sun_dir = d / np.linalg.norm(d)
        self.sun_rgb = np.asarray(self.sun_rgb, float)
        self.ambient_rgb = np.asarray(self.ambient_rgb, float)


@dataclass
class FrameBuffer:
    """Linear RGB (float32, about 0..1), planar depth in metres (float32, inf = sky) and uint16
    instance ids (0 = scenery)."""

    rgb: np.ndarray
    depth: np.ndarray
    ids: np.ndarray

    @staticmethod
    def blank(width: int, height: int) -> "FrameBuffer":
        return FrameBuffer(np.zeros((height, width, 3), np.float32),
                           np.full((height, width), np.inf, np.float32),
                           np.zeros((height, width), np.uint16))

    def copy(self) -> "FrameBuffer":
        return FrameBuffer(self.rgb.copy(), self.depth.copy(), self.ids.copy())


def mul(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """a @ m for row arrays (N, 3) times (3, 3) or (3,), without BLAS: on a small shared
    machine a threaded BLAS call on such thin arrays is several times slower than one core."""
    a = np.asarray(a, float)
    m = np.asarray(m, float)
    return np.einsum("ij,jk->ik" if m.ndim == 2 else "ij,j->i", a, m)


_RAY_CACHE: dict = {}


def camera_rays(camera: Camera) -> np.ndarray:
    """Unit ray directions in the camera frame for every pixel centre (H*W, 3): they depend on
    the lens only, so a swaying camera reuses them (the undistortion is the costly part)."""
    key = camera.intrinsics
    d = _RAY_CACHE.get(key)
    if d is None:
        xy = camera.normalised(camera.pixel_grid())
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        if len(_RAY_CACHE) > 4:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = d
    return d


def _safe_radius(intr) -> float:
    """Largest undistorted normalised radius where the radial model is still monotonic (beyond
    it the polynomial folds points back into the image)."""
    if not intr.has_distortion:
        return np.inf
    k1, k2, p1, p2, k3, k4, k5, k6 = intr.dist_array
    r = np.linspace(0.0, 4.0, 4001)
    r2 = r * r
    rd = r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    bad = np.flatnonzero(np.diff(rd) <= 0)
    return float(r[bad[0]] * 0.95) if bad.size else 4.0


class Rasterizer:
    """Rasterises meshes and lines for one camera (its pose and lens, at its image size)."""

    def __init__(self, camera: Camera, near: float = 0.5, min_alpha: float = 0.22) -> None:
        self.camera = camera
        self.intr = camera.intrinsics
        self.W, self.H = camera.size
        self.near = float(near)
        self.min_alpha = float(min_alpha)
        self.r_safe = _safe_radius(self.intr)
        self.centre = camera.pose.centre
        self.R_cw = camera.pose.R_cw
        # normalised (undistorted) half-extents of the view, with a margin, for line clipping
        w, h = self.W, self.H
        border = np.concatenate([
            np.stack([np.linspace(-0.5, w - 0.5, 64), np.full(64, -0.5)], 1),
            np.stack([np.linspace(-0.5, w - 0.5, 64), np.full(64, h - 0.5)], 1),
            np.stack([np.full(64, -0.5), np.linspace(-0.5, h - 0.5, 64)], 1),
            np.stack([np.full(64, w - 0.5), np.linspace(-0.5, h - 0.5, 64)], 1)])
        xy = camera.normalised(border)
        self.x_lim = float(np.abs(xy[:, 0]).max() * 1.08 + 0.02)
        self.y_lim = float(np.abs(xy[:, 1]).max() * 1.08 + 0.02)
        self._rays = None

    # ----------------------------------------------------------------------------- projection
    def to_camera(self, points) -> np.ndarray:
        return mul(np.asarray(points, float).reshape(-1, 3) - self.centre, self.R_cw)

    def project_camera(self, pc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) -> pixel coordinates (N, 2) (NaN behind the near plane)."""
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zz = np.where(z > 1e-6, z, np.nan)
            xn, yn = pc[:, 0] / zz, pc[:, 1] / zz
        k = self.intr
        if k.has_distortion:
            xd, yd = k.distort(xn, yn)
            far = ~(xn * xn + yn * yn <= self.r_safe ** 2)
            xd = np.where(far, xn, xd)
            yd = np.where(far, yn, yd)
        else:
            xd, yd = xn, yn
        return np.stack([k.fx * xd + k.cx, k.fy * yd + k.cy], axis=1), z

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions in the site frame for every pixel centre (H*W, 3) and the camera z
        component of each (planar depth = distance along the ray x that component); cached."""
        if self._rays is None:
            d = camera_rays(self.camera)
            self._rays = (mul(d, self.camera.pose.R_wc), d[:, 2].copy())
        return self._rays

    # ----------------------------------------------------------------------------- triangles
    def fragments(self, mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pixel index, planar depth float32, face index) of every covered pixel centre."""
        empty = (np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.int64))
        if mesh.n_faces == 0:
            return empty
        pc = self.to_camera(mesh.vertices)
        uv, z = self.project_camera(pc)
        F = mesh.faces
        U, V, Z = uv[F, 0], uv[F, 1], z[F]
        W, H = self.W, self.H
        with np.errstate(invalid="ignore"):
            ok = np.all(Z > self.near, axis=1) & np.all(np.isfinite(U), axis=1)
            x0 = np.ceil(np.nanmin(np.where(ok[:, None], U, 0), axis=1))
            x1 = np.floor(np.nanmax(np.where(ok[:, None], U, 0), axis=1))
            y0 = np.ceil(np.nanmin(np.where(ok[:, None], V, 0), axis=1))
            y1 = np.floor(np.nanmax(np.where(ok[:, None], V, 0), axis=1))
        x0 = np.clip(x0, 0, W - 1)
        x1 = np.clip(x1, -1, W - 1)
        y0 = np.clip(y0, 0, H - 1)
        y1 = np.clip(y1, -1, H - 1)
        area = (U[:, 1] - U[:, 0]) * (V[:, 2] - V[:, 0]) - (U[:, 2] - U[:, 0]) * (V[:, 1] - V[:, 0])
        ok &= (x0 <= x1) & (y0 <= y1) & (np.abs(area) > 1e-10)
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return empty
        U, V, Z, area = U[idx], V[idx], Z[idx], area[idx]
        x0, x1, y0, y1 = x0[idx], x1[idx], y0[idx], y1[idx]
        # edge-function coefficients: w_i = A_i * x + B_i * y + C_i  (normalised by area)
        A = np.empty((len(idx), 3))
        B = np.empty((len(idx), 3))
        C = np.empty((len(idx), 3))
        for i, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):
            ax, ay, bx, by = U[:, a], V[:, a], U[:, b], V[:, b]
            A[:, i] = -(by - ay) / area
            B[:, i] = (bx - ax) / area
            C[:, i] = ((by - ay) * ax - (bx - ax) * ay) / area
        iz = 1.0 / Z
        bw = (x1 - x0 + 1).astype(np.int64)
        bh = (y1 - y0 + 1).astype(np.int64)
        kw = np.ceil(np.log2(bw)).astype(np.int64)
        kh = np.ceil(np.log2(bh)).astype(np.int64)
        big = bw * bh > _BIG
        key = np.where(big, -1, kw * 32 + kh)
        out_p, out_z, out_f = [], [], []

        def emit(sel, px, py, inside_extra=None):
            # px, py: (T, S) pixel centres for faces sel
            w0 = A[sel, 0, None] * px + B[sel, 0, None] * py + C[sel, 0, None]
            w1 = A[sel, 1, None] * px + B[sel, 1, None] * py + C[sel, 1, None]
            w2 = 1.0 - w0 - w1
            inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
            if inside_extra is not None:
                inside &= inside_extra
            r, c = np.nonzero(inside)
            if r.size == 0:
                return
            s = sel[r]
            inv = w0[r, c] * iz[s, 0] + w1[r, c] * iz[s, 1] + w2[r, c] * iz[s, 2]
            out_p.append((py[r, c] * W + px[r, c]).astype(np.int64))
            out_z.append((1.0 / inv).astype(np.float32))
            out_f.append(idx[s])

        for k in np.unique(key):
            sel_all = np.flatnonzero(key == k)
            if k < 0:
                for s in sel_all:
                    xs = np.arange(x0[s], x1[s] + 1)
                    ys = np.arange(y0[s], y1[s] + 1)
                    step = max(1, _MAX_FRAGS // max(len(xs), 1))
                    for r0 in range(0, len(ys), step):
                        yy, xx = np.meshgrid(ys[r0:r0 + step], xs, indexing="ij")
                        emit(np.full(1, s), xx.reshape(1, -1), yy.reshape(1, -1))
                continue
            SW, SH = 1 << int(k // 32), 1 << int(k % 32)
            ox = np.tile(np.arange(SW, dtype=float), SH)
            oy = np.repeat(np.arange(SH, dtype=float), SW)
            chunk = max(1, _MAX_FRAGS // (SW * SH))
            for c0 in range(0, len(sel_all), chunk):
                sel = sel_all[c0:c0 + chunk]
                px = x0[sel, None] + ox
                py = y0[sel, None] + oy
                emit(sel, px, py, (px <= x1[sel, None]) & (py <= y1[sel, None]))
        if not out_p:
            return empty
        return np.concatenate(out_p), np.concatenate(out_z), np.concatenate(out_f)

    def face_colors(self, mesh: Mesh, light: Light) -> np.ndarray:
        """Lambert shading per face (two-sided: normals turned towards the camera)."""
        t = mesh.vertices[mesh.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        centroid = t.mean(axis=1)
        to_cam = self.centre - centroid
        flip = np.einsum("ij,ij->i", n, to_cam) < 0
        n[flip] *= -1
        lam = np.clip(mul(n, light.sun_dir), 0.0, None)
        # sky light: more for up-facing faces
        sky = 0.75 + 0.25 * n[:, 2]
        shade = lam[:, None] * light.sun_rgb + sky[:, None] * light.ambient_rgb
        if light.headlight > 0:
            dist = np.linalg.norm(to_cam, axis=1)
            view = to_cam / np.maximum(dist, 1e-9)[:, None]
            hl = light.headlight * np.abs(np.einsum("ij,ij->i", n, view)) * \
                np.minimum((light.headlight_ref_m / np.maximum(dist, 1.0)) ** 2, 2.0)
            shade = shade + hl[:, None]
        return (mesh.colors * shade).astype(np.float32)

    def draw_mesh(self, fb: FrameBuffer, mesh: Mesh, light: Light, colors: np.ndarray | None = None) -> None:
        """Z-tested fill of the mesh into the frame buffer."""
        pix, z, f = self.fragments(mesh)
        if pix.size == 0:
            return
        if colors is None:
            colors = self.face_colors(mesh, light)
        depth = fb.depth.reshape(-1)
        np.minimum.at(depth, pix, z)
        win = z <= depth[pix]
        pw, fw = pix[win], f[win]
        fb.rgb.reshape(-1, 3)[pw] = colors[fw]
        fb.ids.reshape(-1)[pw] = mesh.ids[fw]

    def coverage(self, mesh: Mesh) -> np.ndarray:
        """Boolean (H, W): pixels any face covers (no depth test)."""
        out = np.zeros(self.H * self.W, bool)
        pix, _, _ = self.fragments(mesh)
        out[pix] = True
        return out.reshape(self.H, self.W)

    # ----------------------------------------------------------------------------- lines
    def _clip_lines(self, lines: Lines):
        pa = self.to_camera(lines.a)
        pb = self.to_camera(lines.b)
        keep = np.ones(len(pa), bool)
        planes = ((np.array([0.0, 0.0, 1.0]), -self.near),
                  (np.array([-1.0, 0.0, self.x_lim]), 0.0), (np.array([1.0, 0.0, self.x_lim]), 0.0),
                  (np.array([0.0, -1.0, self.y_lim]), 0.0), (np.array([0.0, 1.0, self.y_lim]), 0.0))
        for n, off in planes:
            da = mul(pa, n) + off
            db = mul(pb, n) + off
            keep &= ~((da < 0) & (db < 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                t = da / (da - db)
            ma = (da < 0) & keep
            mb = (db < 0) & keep
            hit = pa + (pb - pa) * t[:, None]
            pa = np.where(ma[:, None], hit, pa)
            pb = np.where(mb[:, None], hit, pb)
        return pa, pb, keep

    def draw_lines(self, fb: FrameBuffer, lines: Lines, light: Light, shade: bool = True) -> None:
        """Anti-aliased, depth-tested thin lines (see module doc)."""
        if lines.n == 0:
            return
        pa, pb, keep = self._clip_lines(lines)
        if not keep.any():
            return
        sel = np.flatnonzero(keep)
        pa, pb = pa[sel], pb[sel]
        width = lines.width[sel]
        ids = lines.ids[sel]
        if shade:
            d = lines.b[sel] - lines.a[sel]
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            facing = np.sqrt(np.clip(1.0 - mul(d, light.sun_dir) ** 2, 0.0, 1.0))
            s = 0.6 * facing[:, None] * light.sun_rgb + 0.9 * light.ambient_rgb
            if light.headlight > 0:
                dist = np.linalg.norm(0.5 * (pa + pb), axis=1)
                s = s + (light.headlight * 0.7 * np.minimum((light.headlight_ref_m / np.maximum(dist, 1.0)) ** 2, 2.0))[:, None]
            cols = lines.colors[sel] * s
        else:
            cols = lines.colors[sel].astype(float)
        # subdivide long segments so that they follow the lens distortion
        f = self.intr.fx
        zmin = np.maximum(np.minimum(pa[:, 2], pb[:, 2]), self.near)
        n_sub = np.clip(np.ceil(f * np.linalg.norm(pb - pa, axis=1) / zmin / 40.0), 1, 64).astype(int)
        if n_sub.max() > 1:
            rep = np.repeat(np.arange(len(pa)), n_sub)
            start = np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
            k = np.arange(len(rep)) - start
            t0 = (k / n_sub[rep])[:, None]
            t1 = ((k + 1) / n_sub[rep])[:, None]
            d = pb[rep] - pa[rep]
            pa, pb = pa[rep] + t0 * d, pa[rep] + t1 * d
            width, ids, cols = width[rep], ids[rep], cols[rep]
        ua, _ = self.project_camera(pa)
        ub, _ = self.project_camera(pb)
        zmid = 0.5 * (pa[:, 2] + pb[:, 2])
        wpx = f * width / zmid
        thick = np.maximum(1, np.rint(wpx)).astype(int)
        alpha = np.clip(wpx, self.min_alpha, 1.0)
        # region of interest
        allu = np.concatenate([ua[:, 0], ub[:, 0]])
        allv = np.concatenate([ua[:, 1], ub[:, 1]])
        pad = int(thick.max()) + 3
        rx0 = int(max(0, np.floor(allu.min()) - pad))
        rx1 = int(min(self.W, np.ceil(allu.max()) + pad + 1))
        ry0 = int(max(0, np.floor(allv.min()) - pad))
        ry1 = int(min(self.H, np.ceil(allv.max()) + pad + 1))
        if rx0 >= rx1 or ry0 >= ry1:
            return
        h, w = ry1 - ry0, rx1 - rx0
        cov = np.zeros((h, w), np.uint8)
        col = np.zeros((h, w, 3), np.float32)
        ldep = np.full((h, w), np.inf, np.float32)
        use_ids = bool(ids.any())
        lid = np.zeros((h, w), np.uint16) if use_ids else None
        order = np.argsort(-zmid, kind="stable")
        A = np.rint((ua - [rx0, ry0]) * _SCALE).astype(np.int64)
        B = np.rint((ub - [rx0, ry0]) * _SCALE).astype(np.int64)
        lim = 1 << 28
        A = np.clip(A, -lim, lim)
        B = np.clip(B, -lim, lim)
        line = cv2.line
        aa = cv2.LINE_AA
        l8 = cv2.LINE_8
        for i in order.tolist():
            p0 = (int(A[i, 0]), int(A[i, 1]))
            p1 = (int(B[i, 0]), int(B[i, 1]))
            t = int(thick[i])
            line(cov, p0, p1, int(255 * alpha[i]), t, aa, _SHIFT)
            c = cols[i]
            line(col, p0, p1, (float(c[0]), float(c[1]), float(c[2])), t + 2, l8, _SHIFT)
            line(ldep, p0, p1, float(zmid[i]), t + 2, l8, _SHIFT)
            if use_ids:
                line(lid, p0, p1, int(ids[i]), t + 2, l8, _SHIFT)
        sub_d = fb.depth[ry0:ry1, rx0:rx1]
        front = ldep < sub_d
        a = (cov.astype(np.float32) * (1.0 / 255.0)) * front
        sub_rgb = fb.rgb[ry0:ry1, rx0:rx1]
        sub_rgb += (col - sub_rgb) * a[..., None]
        strong = front & (cov >= 128)
        sub_d[strong] = ldep[strong]
        if use_ids:
            fb.ids[ry0:ry1, rx0:rx1][strong] = lid[strong]
        else:
            fb.ids[ry0:ry1, rx0:rx1][strong] = 0

    def line_coverage(self, lines: Lines) -> np.ndarray:
        """Float32 (H, W) coverage 0..1 of lines, no depth test (used for cast shadows)."""
        out = np.zeros((self.H, self.W), np.uint8)
        if lines.n == 0:
            return out.astype(np.float32)
        pa, pb, keep = self._clip_lines(lines)
        sel = np.flatnonzero(keep)
        if sel.size == 0:
            return out.astype(np.float32)
        pa, pb = pa[sel], pb[sel]
        ua, _ = self.project_camera(pa)
        ub, _ = self.project_camera(pb)
        zmid = 0.5 * (pa[:, 2] + pb[:, 2])
        wpx = self.intr.fx * lines.width[sel] / zmid
        thick = np.maximum(1, np.rint(wpx)).astype(int)
        alpha = np.clip(wpx, 0.0, 1.0)
        A = np.clip(np.rint(ua * _SCALE), -(1 << 28), 1 << 28).astype(np.int64)
        B = np.clip(np.rint(ub * _SCALE), -(1 << 28), 1 << 28).astype(np.int64)
        for i in range(len(sel)):
            if alpha[i] < 0.05:
                continue
            cv2.line(out, (int(A[i, 0]), int(A[i, 1])), (int(B[i, 0]), int(B[i, 1])),
                     int(255 * alpha[i]), int(thick[i]), cv2.LINE_AA, _SHIFT)
        return out.astype(np.float32) / 255.0
