"""The static scene of a site: sky with clouds, textured ground (plane or heightmap) with a road,
lattice towers built from real members, conductors and shield wire on their catenaries, trees,
bushes and buildings. ``StaticScene.render`` draws it once per camera pose into a
``StaticLayer``; actors are drawn on top of a copy every frame.

Ground is cast per pixel (exact for both ground models: a plane analytically, a heightmap by a
coarse mesh rasterised for the first guess and Newton steps on the bilinear surface), so ground
depth lifted back with the site camera lands on the ground model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.catenary import Catenary

from .mesh import Lines, Mesh, box, cone, cylinder, prism, sphere, subdivide
from .raster import FrameBuffer, Light, Rasterizer, mul


# --------------------------------------------------------------------------------------------
# configuration

@dataclass
class Road:
    points: np.ndarray        # (K, 2) centre line, site xy
    width: float = 7.0


@dataclass
class Scenery:
    """What is placed around the span (all from the seed unless given)."""

    trees: int = 40
    bushes: int = 30
    buildings: int = 3
    roads: list[Road] = field(default_factory=list)
    clouds: float = 0.4                       # cloud cover 0..1
    keep_clear: list = field(default_factory=list)   # polylines (K, 2) kept free, or (polyline, radius)
    keep_clear_radius: float = 10.0
    sag_state: float | None = None            # 0 = tightest, 1 = loosest curve of the envelope
    region: tuple[float, float, float, float] | None = None      # x0, x1, y0, y1 for scenery


@dataclass
class Sky:
    horizon: np.ndarray
    zenith: np.ndarray
    cloud: np.ndarray


def sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


# --------------------------------------------------------------------------------------------
# procedural noise

def periodic_noise(rng: np.random.Generator, n: int = 256, beta: float = 2.0) -> np.ndarray:
    """Tileable fractal noise (n x n, float32, zero mean, unit std) by spectral synthesis."""
    k = np.fft.fftfreq(n)
    kk = np.sqrt(k[:, None] ** 2 + k[None, :] ** 2)
    kk[0, 0] = 1.0
    amp = kk ** (-beta / 2)
    amp[0, 0] = 0.0
    amp[kk > 0.25] = 0.0
    phase = rng.random((n, n)) * 2 * np.pi
    f = np.real(np.fft.ifft2(amp * np.exp(1j * phase)))
    f = (f - f.mean()) / (f.std() + 1e-12)
    return f.astype(np.float32)


def sample_tex(tex: np.ndarray, x: np.ndarray, y: np.ndarray, scale: float) -> np.ndarray:
    """Bilinear, wrapping lookup of a periodic texture at world (x, y) with period ``scale``."""
    n = tex.shape[0]
    shape = np.shape(x)
    u = np.mod(np.asarray(x, float).ravel() / scale * n, n).astype(np.float32)
    v = np.mod(np.asarray(y, float).ravel() / scale * n, n).astype(np.float32)
    k = u.size
    cols = 1024
    rows = -(-k // cols) if k else 0
    pad = rows * cols - k
    u = np.concatenate([u, np.zeros(pad, np.float32)]).reshape(rows, cols)
    v = np.concatenate([v, np.zeros(pad, np.float32)]).reshape(rows, cols)
    if k == 0:
        return np.zeros(shape, np.float32)
    out = cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.ravel()[:k].reshape(shape)


# --------------------------------------------------------------------------------------------
# towers

@dataclass
class TowerFrame:
    id: str
    base: np.ndarray          # (3,)
    height: float
    base_width: float
    top_width: float
    axis_u: np.ndarray        # unit horizontal vector of the square's first side
    axis_v: np.ndarray


def tower_frame(tower) -> TowerFrame:
    fp0 = tower.body[0].footprint
    fp1 = tower.body[-1].footprint
    base = np.asarray(tower.position, float)
    e = fp0[1] - fp0[0]
    bw = float(np.linalg.norm(e))
    tw = float(np.linalg.norm(fp1[1] - fp1[0]))
    # the last prism starts below the top: extrapolate the taper to the full height
    z0, z1 = tower.body[-1].z_min - base[2], tower.body[-1].z_max - base[2]
    if len(tower.body) > 1 and z1 > z0:
        zb0 = tower.body[0].z_min - base[2]
        slope = (tw - bw) / max(z0 - zb0, 1e-6)
        tw = max(0.6, bw + slope * (tower.height - zb0))
    u = np.array([e[0], e[1], 0.0]) / max(bw, 1e-9)
    v = np.array([-u[1], u[0], 0.0])
    return TowerFrame(tower.id, base, float(tower.height), bw, tw, u, v)


STEEL = np.array([0.58, 0.60, 0.62], np.float32)
INSULATOR = np.array([0.55, 0.66, 0.60], np.float32)


def lattice_tower(tf: TowerFrame, attachments: list[np.ndarray], line_dir: np.ndarray,
                  insulator_m: float, skip_near: np.ndarray | None = None) -> Lines:
    """Legs, horizontal and X bracing members, cross-arms to every attachment point and insulator
    strings, as width-carrying segments."""
    segs_a, segs_b, widths, colors = [], [], [], []

    def add(a, b, w, c=STEEL):
        segs_a.append(np.asarray(a, float))
        segs_b.append(np.asarray(b, float))
        widths.append(w)
        colors.append(c)

    H = tf.height
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])

    def ring(z):
        w = tf.base_width + (tf.top_width - tf.base_width) * z / H
        return np.array([tf.base + c[0] * w * tf.axis_u + c[1] * w * tf.axis_v + [0, 0, z]
                         for c in corners])

    # levels: bigger panels at the bottom, smaller at the top
    levels = [0.0]
    while levels[-1] < H - 1e-6:
        z = levels[-1]
        w = tf.base_width + (tf.top_width - tf.base_width) * z / H
        levels.append(min(H, z + max(1.6, 0.85 * w)))
    rings = [ring(z) for z in levels]
    leg_w = 0.12 + 0.012 * tf.base_width
    for k in range(len(levels) - 1):
        r0, r1 = rings[k], rings[k + 1]
        for i in range(4):
            j = (i + 1) % 4
            add(r0[i], r1[i], leg_w)                      # leg
            add(r0[i], r1[j], leg_w * 0.45)               # X bracing
            add(r0[j], r1[i], leg_w * 0.45)
            add(r1[i], r1[j], leg_w * 0.5)                # horizontal
    ld = np.asarray(line_dir, float)
    ld = ld / np.linalg.norm(ld)
    perp = np.array([-ld[1], ld[0], 0.0])
    for p in attachments:
        rel = p - tf.base
        off = float(rel @ perp)
        arm_z = float(p[2] - tf.base[2]) + insulator_m
        w = tf.base_width + (tf.top_width - tf.base_width) * min(max(arm_z, 0.0), H) / H
        if abs(off) <= 0.5 * w + 0.3:
            # earth-wire peak: a small pyramid up to the attachment
            top = ring(H)
            for c in top:
                add(c, p, leg_w * 0.6)
            continue
        side = np.sign(off)
        tip = tf.base + off * perp + [0, 0, arm_z]
        along = 0.45 * w
        root_z = arm_z
        for s in (-1, 1):
            root = tf.base + side * 0.5 * w * perp + s * along * ld + [0, 0, root_z]
            root_up = root + [0, 0, min(0.9 + 0.04 * abs(off), 2.5)]
            add(root, tip, leg_w * 0.7)                   # lower chords
            add(root_up, tip, leg_w * 0.6)                # upper chords
            n_panel = max(2, int(abs(off) / 1.5))
            for q in range(1, n_panel):
                f = q / n_panel
                a = root + (tip - root) * f
                b = root_up + (tip - root_up) * f
                add(a, b, leg_w * 0.3)
        # insulator string
        add(tip, p, 0.26, INSULATOR)
    lines = Lines(np.array(segs_a), np.array(segs_b), np.array(widths), np.array(colors, np.float32),
                  np.zeros(len(segs_a), np.uint16))
    if skip_near is not None:
        mid = 0.5 * (lines.a + lines.b)
        far = np.linalg.norm(mid - skip_near, axis=1) > 2.5
        lines = Lines(lines.a[far], lines.b[far], lines.width[far], lines.colors[far], lines.ids[far])
    return lines


# --------------------------------------------------------------------------------------------
# scenery objects

def tree(rng, x, y, z, kind=None) -> Mesh:
    kind = kind or ("conifer" if rng.random() < 0.35 else "broadleaf")
    h = float(rng.uniform(5.0, 14.0))
    trunk_c = np.array([0.32, 0.24, 0.16]) * rng.uniform(0.8, 1.1)
    green = np.array([0.17, 0.30, 0.12]) * rng.uniform(0.75, 1.25, 3)
    parts = []
    if kind == "conifer":
        parts.append(cylinder((x, y, z), (x, y, z + h * 0.3), 0.18 + 0.015 * h, 5, trunk_c))
        r = h * 0.22
        for k in range(3):
            z0 = z + h * (0.2 + 0.25 * k)
            parts.append(cone((x, y, z0), h * 0.45, r * (1 - 0.25 * k), 7, green * (0.9 + 0.08 * k)))
    else:
        parts.append(cylinder((x, y, z), (x, y, z + h * 0.5), 0.15 + 0.02 * h, 5, trunk_c))
        r = h * rng.uniform(0.25, 0.38)
        for _ in range(int(rng.integers(1, 4))):
            c = (x + rng.normal(0, r * 0.3), y + rng.normal(0, r * 0.3), z + h - r + rng.normal(0, r * 0.2))
            parts.append(sphere(c, (r, r, r * 0.85), green * rng.uniform(0.85, 1.15), 0.35, rng))
    return Mesh.concat(parts)


def bush(rng, x, y, z) -> Mesh:
    r = float(rng.uniform(0.6, 1.6))
    g = np.array([0.20, 0.32, 0.13]) * rng.uniform(0.7, 1.2, 3)
    return sphere((x, y, z + r * 0.6), (r * 1.2, r, r * 0.8), g, 0.4, rng)


def building(rng, x, y, z, heading_deg) -> Mesh:
    from .mesh import heading_rotation
    L = float(rng.uniform(8, 18))
    W = float(rng.uniform(6, 10))
    H = float(rng.uniform(3, 7))
    wall = np.array(rng.choice([[0.82, 0.80, 0.74], [0.70, 0.55, 0.45], [0.75, 0.74, 0.70], [0.62, 0.64, 0.68]]))
    roof = np.array(rng.choice([[0.55, 0.22, 0.18], [0.38, 0.40, 0.44], [0.25, 0.38, 0.55]]))
    body = box((L, W, H), (0, 0, H / 2), wall)
    ridge = float(rng.uniform(1.5, 3.0))
    v = np.array([[-L / 2 - 0.3, -W / 2 - 0.4, H], [L / 2 + 0.3, -W / 2 - 0.4, H],
                  [L / 2 + 0.3, W / 2 + 0.4, H], [-L / 2 - 0.3, W / 2 + 0.4, H],
                  [-L / 2 - 0.3, 0, H + ridge], [L / 2 + 0.3, 0, H + ridge]])
    f = np.array([[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5]], np.int32)
    cols = np.array([roof, roof, roof, roof, wall, wall], np.float32)
    rm = Mesh(v, f, cols, np.zeros(6, np.uint16))
    m = Mesh.concat([body, rm])
    m = subdivide(m, 3.0)
    return m.transformed(heading_rotation(heading_deg), (x, y, z))


def _dist_to_polyline(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    poly = np.asarray(poly, float).reshape(-1, 2)
    if len(poly) == 1:
        return np.linalg.norm(xy - poly[0], axis=-1)
    best = np.full(xy.shape[:-1], np.inf)
    for a, b in zip(poly[:-1], poly[1:]):
        ab = b - a
        t = np.clip(((xy - a) @ ab) / max(ab @ ab, 1e-12), 0, 1)
        d = np.linalg.norm(xy - (a + t[..., None] * ab), axis=-1)
        best = np.minimum(best, d)
    return best


# --------------------------------------------------------------------------------------------
# the scene

@dataclass
class StaticLayer:
    fb: FrameBuffer
    ground: np.ndarray            # bool (H, W): the visible surface is ground
    ground_direct: np.ndarray     # float32 (H, W, 3): sunlight part of ground pixels (for shadows)


def conductor_curves(site, sag_state: float | None) -> dict[str, Catenary]:
    """The conductors as they hang in this scene: nominal, or at ``sag_state`` in the envelope."""
    out = {}
    for c in site.conductors:
        if sag_state is None or c.c_min == c.c_max:
            out[c.id] = c.curve
        else:
            s = float(np.clip(sag_state, 0.0, 1.0))
            inv = (1 - s) / c.c_max + s / c.c_min
            out[c.id] = Catenary(c.p1, c.p2, 1.0 / inv)
    return out


class StaticScene:
    def __init__(self, site, scenery: Scenery, seed: int = 0) -> None:
        self.site = site
        self.scenery = scenery
        rng = np.random.default_rng([seed, 7])
        self.tex = [periodic_noise(rng, 256, b) for b in (2.0, 2.6, 3.2)]
        self.cloud_tex = periodic_noise(rng, 256, 3.0)
        self.curves = conductor_curves(site, scenery.sag_state)
        self.voltage = float(site.voltage_kv)
        cam = site.camera.pose.centre
        # line direction and corridor
        t0 = np.asarray(site.towers[0].position, float)
        t1 = np.asarray(site.towers[-1].position, float) if len(site.towers) > 1 else t0 + [0, 1, 0]
        ld = t1 - t0
        ld[2] = 0
        self.line_dir = ld / max(np.linalg.norm(ld), 1e-9)
        ins = 0.3 + 0.012 * self.voltage
        tower_lines = []
        for tw in site.towers:
            tf = tower_frame(tw)
            att = []
            for c in self.curves.values():
                for p in (np.asarray(c.p1), np.asarray(c.p2)):
                    if np.hypot(*(p[:2] - tf.base[:2])) < tf.base_width + 12:
                        att.append(p)
            tower_lines.append(lattice_tower(tf, att, self.line_dir, ins, skip_near=cam))
        wire = []
        for c in site.conductors:
            curve = self.curves[c.id]
            pts = curve.sample(2.0)
            width = 0.024 + 0.00006 * self.voltage if c.kind == "phase" else 0.013
            color = (0.62, 0.63, 0.64) if c.kind == "phase" else (0.42, 0.43, 0.44)
            wire.append(Lines.polyline(pts, width, color))
        self.tower_lines = Lines.concat(tower_lines)
        self.wire_lines = Lines.concat(wire)
        self.meshes = self._scenery(rng, cam)

    def _scenery(self, rng, cam) -> Mesh:
        site, sc = self.site, self.scenery
        g = site.ground
        if sc.region is not None:
            x0, x1, y0, y1 = sc.region
        else:
            xs = [t.position[0] for t in site.towers] + [cam[0]]
            ys = [t.position[1] for t in site.towers] + [cam[1]]
            x0, x1 = min(xs) - 150, max(xs) + 150
            y0, y1 = min(ys) - 150, max(ys) + 150
        towers = np.array([t.position[:2] for t in site.towers])
        t0 = towers[0]
        perp = np.array([-self.line_dir[1], self.line_dir[0]])
        lat_half = max(abs((np.asarray(c.p1[:2]) - t0) @ perp) for c in site.conductors) + 8.0

        def ok(x, y, clear):
            p = np.array([x, y])
            rel = p - t0
            along = rel @ self.line_dir[:2]
            span = np.linalg.norm(towers[-1] - t0) if len(towers) > 1 else 0
            if -20 < along < span + 20 and abs(rel @ perp) < lat_half + clear:
                return False
            if np.min(np.linalg.norm(towers - p, axis=1)) < 15 + clear:
                return False
            if np.hypot(x - cam[0], y - cam[1]) < 35 + clear:
                return False
            for road in sc.roads:
                if _dist_to_polyline(p, road.points) < road.width / 2 + 2 + clear:
                    return False
            for item in sc.keep_clear:
                poly, rad = item if isinstance(item, tuple) else (item, sc.keep_clear_radius)
                if _dist_to_polyline(p, poly) < rad + clear:
                    return False
            return True

        parts = []

        def place(n, make, clear):
            tries = 0
            placed = 0
            while placed < n and tries < n * 30:
                tries += 1
                x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
                if not ok(x, y, clear):
                    continue
                parts.append(make(x, y, float(g.height(x, y))))
                placed += 1

        place(sc.buildings, lambda x, y, z: building(rng, x, y, z - 0.2, float(rng.uniform(0, 180))), 8.0)
        place(sc.trees, lambda x, y, z: tree(rng, x, y, z - 0.1), 2.0)
        place(sc.bushes, lambda x, y, z: bush(rng, x, y, z - 0.2), 0.5)
        return Mesh.concat(parts)

    # ------------------------------------------------------------------------------ sky
    def sky_colors(self, dirs: np.ndarray, sky: Sky, light: Light) -> np.ndarray:
        el = np.clip(dirs[:, 2], -1, 1)
        t = np.clip(el / 0.5, 0.0, 1.0) ** 0.6
        col = sky.horizon[None] * (1 - t[:, None]) + sky.zenith[None] * t[:, None]
        cover = self.scenery.clouds
        if cover > 0:
            up = np.maximum(el, 0.02)
            cx = dirs[:, 0] / up * 1500.0
            cy = dirs[:, 1] / up * 1500.0
            n1 = sample_tex(self.cloud_tex, cx, cy, 7000.0)
            n2 = sample_tex(self.tex[2], cx, cy, 2600.0)
            dens = np.clip((n1 + 0.3 * n2) * 0.55 + (cover - 0.5) * 1.5, 0.0, 1.0) ** 1.5
            dens *= np.clip((el - 0.005) / 0.08, 0.0, 1.0)
            shade = (0.78 + 0.22 * np.clip(1.0 - dens, 0, 1) + 0.06 * np.clip(n2, -1, 1))[:, None] * sky.cloud[None]
            col = col * (1 - dens[:, None]) + shade * dens[:, None]
        return col.astype(np.float32)

    # ------------------------------------------------------------------------------ ground
    def ground_depth(self, r: Rasterizer) -> np.ndarray:
        """Planar depth (H*W,) of the ground for every pixel (inf where the ray misses)."""
        dirs, dz = r.pixel_rays()
        o = r.centre
        g = self.site.ground
        if g.kind == "plane":
            n = g.normal
            with np.errstate(divide="ignore", invalid="ignore"):
                denom = mul(dirs, n)
                t = -(o @ n + g.d) / denom
            t = np.where((denom < -1e-9) & (t > 0), t, np.inf)
            return (t * dz).astype(np.float32)
        return self._heightmap_depth(r, dirs, dz)

    def _heightmap_depth(self, r: Rasterizer, dirs, dz) -> np.ndarray:
        g = self.site.ground
        x0, x1, y0, y1 = g.extent
        step = min(g.spacing) / 4
        far = 4000.0
        cx, cy = r.centre[:2]

        def axis(lo, hi, c):
            inner = np.arange(lo, hi + 1e-6, step)
            outer_lo = [lo - s for s in (3 * step, 10 * step, 30 * step) if lo - s > c - far]
            outer_hi = [hi + s for s in (3 * step, 10 * step, 30 * step) if hi + s < c + far]
            return np.unique(np.concatenate([[min(lo, c) - far], outer_lo, inner, outer_hi, [max(hi, c) + far]]))

        xs, ys = axis(x0, x1, cx), axis(y0, y1, cy)
        X, Y = np.meshgrid(xs, ys)
        Z = g.height(X, Y)
        nx, ny = len(xs), len(ys)
        V = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
        i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
        a = (j * nx + i).ravel()
        F = np.concatenate([np.stack([a, a + 1, a + nx + 1], 1), np.stack([a, a + nx + 1, a + nx], 1)])
        m = Mesh(V, F.astype(np.int32), np.ones((len(F), 3), np.float32), np.zeros(len(F), np.uint16))
        m = subdivide(m, 400.0)
        fb = FrameBuffer.blank(r.W, r.H)
        r.draw_mesh(fb, m, Light(), colors=np.ones((m.n_faces, 3), np.float32))
        return self.refine_ground_depth(r, fb.depth.reshape(-1))

    def refine_ground_depth(self, r: Rasterizer, guess: np.ndarray) -> np.ndarray:
        """Exact ground planar depth (H*W,) from a first guess (inf where none): Newton steps
        on the ground model along each pixel's ray; rays without a guess that point down start
        from the ground height under the camera. Where Newton does not converge the guess is
        kept."""
        g = self.site.ground
        dirs, dz = r.pixel_rays()
        if g.kind == "plane":
            return self.ground_depth(r)
        depth = np.asarray(guess, float).reshape(-1)
        o = r.centre
        t_all = depth / dz
        # rays the coarse mesh missed near the camera (faces crossing the near plane are not
        # drawn): start from the ground height under the camera
        down = ~np.isfinite(depth) & (dirs[:, 2] < -1e-3)
        h0 = float(g.height(o[0], o[1]))
        t_all[down] = (o[2] - h0) / -dirs[down, 2]
        hit = np.isfinite(t_all) & (t_all > 0)
        d = dirs[hit]
        t = t_all[hit]
        for _ in range(8):
            p = o + t[:, None] * d
            h = g.height(p[:, 0], p[:, 1])
            n = g.normal_at(p[:, 0], p[:, 1])
            grad = -n[:, :2] / n[:, 2:3]
            f = p[:, 2] - h
            fp = d[:, 2] - np.einsum("ij,ij->i", grad, d[:, :2])
            fp = np.where(np.abs(fp) < 1e-6, -1e-6, fp)
            t = np.maximum(t - f / fp, 0.1)
        p = o + t[:, None] * d
        good = np.abs(p[:, 2] - g.height(p[:, 0], p[:, 1])) < 0.005
        out = np.full(len(depth), np.inf)
        idx = np.flatnonzero(hit)
        out[idx[good]] = t[good] * dz[hit][good]
        # not converged (grazing rays far out): keep the coarse mesh's depth
        bad = idx[~good]
        out[bad] = np.where(np.isfinite(depth[bad]), depth[bad], np.inf)
        return out.astype(np.float32)

    def ground_colors(self, P: np.ndarray, depth: np.ndarray, r: Rasterizer) -> np.ndarray:
        """Albedo (N, 3) of ground points P (N, 3)."""
        x, y = P[:, 0], P[:, 1]
        foot = depth / r.intr.fx * 3.0
        acc = np.zeros(len(P), np.float32)
        for tex, scale, amp in ((self.tex[0], 2.0, 0.35), (self.tex[1], 11.0, 0.45),
                                (self.tex[2], 60.0, 0.6)):
            w = np.clip(1.5 - foot / scale * 4.0, 0.0, 1.0) * amp
            acc += w * sample_tex(tex, x, y, scale)
        field = sample_tex(self.tex[2], x + 311.0, y - 97.0, 420.0)
        grass = np.array([0.30, 0.40, 0.18], np.float32)
        dry = np.array([0.55, 0.52, 0.33], np.float32)
        soil = np.array([0.45, 0.36, 0.26], np.float32)
        mix = np.clip(0.5 + 0.5 * field, 0, 1)[:, None]
        base = grass * (1 - mix) + dry * mix
        soil_w = np.clip(field - 1.1, 0, 1)[:, None]
        base = base * (1 - soil_w) + soil * soil_w
        col = base * (1.0 + 0.18 * acc[:, None])
        for road in self.scenery.roads:
            dist = _dist_to_polyline(np.column_stack([x, y]), road.points)
            half = road.width / 2
            shoulder = (dist < half + 1.2) & (dist >= half)
            asphalt = dist < half
            col[shoulder] = np.array([0.52, 0.49, 0.44], np.float32) * (1 + 0.1 * acc[shoulder, None])
            col[asphalt] = np.array([0.24, 0.24, 0.25], np.float32) * (1 + 0.06 * acc[asphalt, None])
            # dashed centre line
            pts = np.asarray(road.points, float)
            seg = pts[-1] - pts[0]
            along = (np.column_stack([x, y]) - pts[0]) @ (seg / max(np.linalg.norm(seg), 1e-9))
            mark = asphalt & (dist < 0.08 + foot * 0.02) & (np.mod(along, 9.0) < 4.5)
            col[mark] = np.array([0.85, 0.85, 0.8], np.float32)
        return col

    # ------------------------------------------------------------------------------ shadows
    def shadow_mesh(self, mesh: Mesh, sun: np.ndarray) -> Mesh:
        """The mesh flattened onto the ground along the sun direction."""
        v = mesh.vertices
        g = self.site.ground
        s = sun / max(sun[2], 0.05)
        h = g.height(v[:, 0], v[:, 1])
        p = v - s * (v[:, 2] - h)[:, None]
        h2 = g.height(p[:, 0], p[:, 1])
        p = v - s * (v[:, 2] - h2)[:, None]
        p[:, 2] = g.height(p[:, 0], p[:, 1]) + 0.02
        return Mesh(p, mesh.faces, mesh.colors, mesh.ids)

    def shadow_lines(self, lines: Lines, sun: np.ndarray) -> Lines:
        g = self.site.ground
        s = sun / max(sun[2], 0.05)

        def flat(v):
            h = g.height(v[:, 0], v[:, 1])
            p = v - s * (v[:, 2] - h)[:, None]
            p = v - s * (v[:, 2] - g.height(p[:, 0], p[:, 1]))[:, None]
            p[:, 2] = g.height(p[:, 0], p[:, 1]) + 0.02
            return p
        return Lines(flat(lines.a), flat(lines.b), lines.width, lines.colors, lines.ids)

    # ------------------------------------------------------------------------------ render
    def render(self, r: Rasterizer, light: Light, sky: Sky) -> StaticLayer:
        W, H = r.W, r.H
        dirs, dz = r.pixel_rays()
        gdepth = self.ground_depth(r)
        is_g = np.isfinite(gdepth)
        rgb = np.zeros((H * W, 3), np.float32)
        rgb[~is_g] = self.sky_colors(dirs[~is_g], sky, light)
        direct = np.zeros((H * W, 3), np.float32)
        if is_g.any():
            t = gdepth[is_g] / dz[is_g]
            P = r.centre + t[:, None] * dirs[is_g]
            alb = self.ground_colors(P, gdepth[is_g], r)
            n = self.site.ground.normal_at(P[:, 0], P[:, 1])
            lam = np.clip(mul(n, light.sun_dir), 0, None)
            amb = alb * light.ambient_rgb
            dirc = alb * (lam[:, None] * light.sun_rgb)
            if light.headlight > 0:
                view = -dirs[is_g]
                hl = light.headlight * np.abs(np.einsum("ij,ij->i", n, view)) * \
                    np.minimum((light.headlight_ref_m / np.maximum(t, 1.0)) ** 2, 2.0)
                amb = amb + alb * hl[:, None]
            rgb[is_g] = amb
            direct[is_g] = dirc
        direct = direct.reshape(H, W, 3)
        # static cast shadows on the ground
        if light.sun_dir[2] > 0.03 and float(np.max(light.sun_rgb)) > 0.05:
            cov = r.coverage(self.shadow_mesh(self.meshes, light.sun_dir)).astype(np.float32)
            lc = r.line_coverage(self.shadow_lines(self.tower_lines, light.sun_dir))
            shadow = np.maximum(cov, lc * 0.85)
            direct = direct * (1.0 - shadow[..., None])
        rgb = rgb.reshape(H, W, 3) + direct
        fb = FrameBuffer(rgb.astype(np.float32), gdepth.reshape(H, W).copy(), np.zeros((H, W), np.uint16))
        r.draw_mesh(fb, self.meshes, light)
        r.draw_lines(fb, self.tower_lines, light)
        r.draw_lines(fb, self.wire_lines, light)
        ground = np.isfinite(gdepth.reshape(H, W)) & (fb.depth >= gdepth.reshape(H, W))
        direct = np.where(ground[..., None], direct, 0).astype(np.float32)
        return StaticLayer(fb, ground, direct)
