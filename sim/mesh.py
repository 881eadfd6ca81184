"""Triangle meshes and 3-D line sets for the twin, and the primitives actors and scenery are built
from (boxes, beams between two points, prisms, cylinders, cones, spheres).

A ``Mesh`` carries one albedo colour (RGB, 0..1) and one instance id per face; a ``Lines`` set
carries per segment a physical width in metres (a wire's or an angle-steel member's diameter), a
colour and an id. Everything is in the site frame (x east, y north, z up, metres) once placed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray          # (N, 3) float64
    faces: np.ndarray             # (M, 3) int32 vertex indices
    colors: np.ndarray            # (M, 3) float32 albedo, RGB 0..1
    ids: np.ndarray               # (M,) uint16 instance id (0 = scenery)

    @staticmethod
    def empty() -> "Mesh":
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32),
                    np.zeros(0, np.uint16))

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def transformed(self, R: np.ndarray, t) -> "Mesh":
        """Points p -> R @ p + t."""
        return Mesh(self.vertices @ np.asarray(R, float).T + np.asarray(t, float), self.faces,
                    self.colors, self.ids)

    def with_id(self, ident: int) -> "Mesh":
        return Mesh(self.vertices, self.faces, self.colors, np.full(len(self.faces), ident, np.uint16))

    def triangles(self) -> np.ndarray:
        """(M, 3, 3) corner coordinates."""
        return self.vertices[self.faces]

    @staticmethod
    def concat(meshes: list["Mesh"]) -> "Mesh":
        meshes = [m for m in meshes if m.n_faces]
        if not meshes:
            return Mesh.empty()
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(np.concatenate([m.vertices for m in meshes]),
                    np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]).astype(np.int32),
                    np.concatenate([m.colors for m in meshes]).astype(np.float32),
                    np.concatenate([m.ids for m in meshes]).astype(np.uint16))


@dataclass
class Lines:
    a: np.ndarray                 # (K, 3)
    b: np.ndarray                 # (K, 3)
    width: np.ndarray             # (K,) metres
    colors: np.ndarray            # (K, 3) RGB 0..1
    ids: np.ndarray               # (K,) uint16

    @staticmethod
    def empty() -> "Lines":
        z = np.zeros((0, 3))
        return Lines(z, z.copy(), np.zeros(0), np.zeros((0, 3), np.float32), np.zeros(0, np.uint16))

    @staticmethod
    def polyline(points, width: float, color, ident: int = 0) -> "Lines":
        p = np.asarray(points, float).reshape(-1, 3)
        k = len(p) - 1
        return Lines(p[:-1].copy(), p[1:].copy(), np.full(k, float(width)),
                     np.tile(np.asarray(color, np.float32), (k, 1)), np.full(k, ident, np.uint16))

    @staticmethod
    def segments(a, b, width, color, ident: int = 0) -> "Lines":
        a = np.asarray(a, float).reshape(-1, 3)
        b = np.asarray(b, float).reshape(-1, 3)
        k = len(a)
        return Lines(a, b, np.broadcast_to(np.asarray(width, float), (k,)).copy(),
                     np.broadcast_to(np.asarray(color, np.float32), (k, 3)).copy(),
                     np.full(k, ident, np.uint16))

    @property
    def n(self) -> int:
        return len(self.a)

    def transformed(self, R: np.ndarray, t) -> "Lines":
        R = np.asarray(R, float)
        t = np.asarray(t, float)
        return Lines(self.a @ R.T + t, self.b @ R.T + t, self.width, self.colors, self.ids)

    def with_id(self, ident: int) -> "Lines":
        return Lines(self.a, self.b, self.width, self.colors, np.full(self.n, ident, np.uint16))

    @staticmethod
    def concat(sets: list["Lines"]) -> "Lines":
        sets = [s for s in sets if s.n]
        if not sets:
            return Lines.empty()
        return Lines(np.concatenate([s.a for s in sets]), np.concatenate([s.b for s in sets]),
                     np.concatenate([s.width for s in sets]),
                     np.concatenate([s.colors for s in sets]).astype(np.float32),
                     np.concatenate([s.ids for s in sets]).astype(np.uint16))


# ---------------------------------------------------------------------------------------------
# transforms

def rot_z(deg: float) -> np.ndarray:
    """Rotation about +z by ``deg`` counter-clockwise (seen from above)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def heading_rotation(heading_deg: float) -> np.ndarray:
    """Local frame (x forward, y left, z up) -> site frame for a compass heading (degrees
    clockwise from north): local +x points along the heading."""
    return rot_z(90.0 - heading_deg)


# ---------------------------------------------------------------------------------------------
# primitives (local coordinates)

_BOX_FACES = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                       [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], np.int32)


def _mesh(v, f, color, ident=0) -> Mesh:
    f = np.asarray(f, np.int32)
    return Mesh(np.asarray(v, float), f, np.tile(np.asarray(color, np.float32), (len(f), 1)),
                np.full(len(f), ident, np.uint16))


def box(size, center=(0.0, 0.0, 0.0), color=(0.5, 0.5, 0.5)) -> Mesh:
    """Axis-aligned box of size (lx, ly, lz) around center."""
    lx, ly, lz = (float(s) / 2 for s in size)
    v = np.array([[-lx, -ly, -lz], [lx, -ly, -lz], [lx, ly, -lz], [-lx, ly, -lz],
                  [-lx, -ly, lz], [lx, -ly, lz], [lx, ly, lz], [-lx, ly, lz]]) + np.asarray(center, float)
    return _mesh(v, _BOX_FACES, color)


def frame_along(p0, p1, up_hint=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation whose x axis points from p0 to p1 (y, z completing a right-handed frame)."""
    d = np.asarray(p1, float) - np.asarray(p0, float)
    x = d / max(np.linalg.norm(d), 1e-12)
    up = np.asarray(up_hint, float)
    if abs(x @ up) > 0.95:
        up = np.array([1.0, 0.0, 0.0]) if abs(x[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = np.cross(up, x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1)


def beam(p0, p1, width: float, height: float, color=(0.5, 0.5, 0.5), up_hint=(0, 0, 1),
         taper: float = 1.0) -> Mesh:
    """Rectangular beam from p0 to p1 with cross-section width x height (tapering by ``taper``
    at p1)."""
    p0 = np.asarray(p0, float)
    length = float(np.linalg.norm(np.asarray(p1, float) - p0))
    w, h = width / 2, height / 2
    tw, th = w * taper, h * taper
    v = np.array([[0, -w, -h], [length, -tw, -th], [length, tw, -th], [0, w, -h],
                  [0, -w, h], [length, -tw, th], [length, tw, th], [0, w, h]], float)
    R = frame_along(p0, p1, up_hint)
    return _mesh(v @ R.T + p0, _BOX_FACES, color)


def prism(footprint, z0: float, z1: float, color=(0.5, 0.5, 0.5), top_scale: float = 1.0) -> Mesh:
    """Vertical prism (or frustum with top_scale != 1) over a convex polygon footprint (K, 2)."""
    fp = np.asarray(footprint, float).reshape(-1, 2)
    k = len(fp)
    c = fp.mean(axis=0)
    top = c + (fp - c) * top_scale
    v = np.concatenate([np.column_stack([fp, np.full(k, z0)]), np.column_stack([top, np.full(k, z1)]),
                        [[c[0], c[1], z0], [c[0], c[1], z1]]])
    f = []
    for i in range(k):
        j = (i + 1) % k
        f += [[i, j, k + j], [i, k + j, k + i], [2 * k, j, i], [2 * k + 1, k + i, k + j]]
    return _mesh(v, f, color)


def cylinder(p0, p1, radius: float, n: int = 8, color=(0.5, 0.5, 0.5), radius1: float | None = None) -> Mesh:
    """Closed cylinder (or cone frustum with radius1) from p0 to p1."""
    p0 = np.asarray(p0, float)
    length = float(np.linalg.norm(np.asarray(p1, float) - p0))
    r1 = radius if radius1 is None else radius1
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([np.zeros(n), np.cos(ang), np.sin(ang)])
    v = np.concatenate([ring * [0, radius, radius], ring * [0, r1, r1] + [length, 0, 0],
                        [[0, 0, 0], [length, 0, 0]]])
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    R = frame_along(p0, p1)
    return _mesh(v @ R.T + p0, f, color)


def cone(base_center, height: float, radius: float, n: int = 8, color=(0.2, 0.4, 0.2)) -> Mesh:
    b = np.asarray(base_center, float)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = np.concatenate([np.column_stack([np.cos(ang) * radius, np.sin(ang) * radius, np.zeros(n)]),
                        [[0, 0, height], [0, 0, 0]]]) + b
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n], [n + 1, j, i]]
    return _mesh(v, f, color)


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int32)
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


_ICO = _icosahedron()


def sphere(center, radius, color=(0.5, 0.5, 0.5), jitter: float = 0.0, rng=None) -> Mesh:
    """Low-poly sphere (icosahedron); radius may be a 3-vector (ellipsoid); jitter roughens it."""
    v, f = _ICO
    r = np.broadcast_to(np.asarray(radius, float), (3,))
    vv = v * r
    if jitter and rng is not None:
        vv = vv * (1 + jitter * (rng.random((len(v), 1)) - 0.5))
    return _mesh(vv + np.asarray(center, float), f, color)


def quad(p0, p1, p2, p3, color=(0.5, 0.5, 0.5)) -> Mesh:
    return _mesh([p0, p1, p2, p3], [[0, 1, 2], [0, 2, 3]], color)


def subdivide(mesh: Mesh, max_edge: float) -> Mesh:
    """Splits faces (1 -> 4, repeatedly) until no edge is longer than max_edge, so that large
    faces follow the lens distortion closely."""
    m = mesh
    for _ in range(8):
        t = m.vertices[m.faces]
        e = np.linalg.norm(t - np.roll(t, -1, axis=1), axis=2).max(axis=1)
        big = e > max_edge
        if not big.any():
            return m
        keep = Mesh(m.vertices, m.faces[~big], m.colors[~big], m.ids[~big])
        tb = t[big]
        mids = 0.5 * (tb + np.roll(tb, -1, axis=1))   # m01, m12, m20
        a, b, c = tb[:, 0], tb[:, 1], tb[:, 2]
        m01, m12, m20 = mids[:, 0], mids[:, 1], mids[:, 2]
        tris = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                               np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])
        nb = len(tb)
        new = Mesh(tris.reshape(-1, 3), np.arange(4 * nb * 3, dtype=np.int32).reshape(-1, 3),
                   np.tile(m.colors[big], (4, 1)), np.tile(m.ids[big], 4))
        m = Mesh.concat([keep, new])
    return m
