"""Where the site's own towers appear in the image, so a detection that *is* one is not a hazard.

The camera is calibrated and the towers are in the site file, so each tower's silhouette is known
in pixels. A detector trained on lattice tower cranes sometimes calls the line's own tower (or the
one carrying the camera) a tower crane; measured, that "crane" stands on the tower and sits in
ALARM forever. A detection is taken for a site tower only when both hold:

* most of its box lies on the tower's silhouette (``min_inside``), and
* it covers a large share of the silhouette's visible part (``min_cover``): it is tower-sized.

A real machine in front of a tower fails the second test (it covers a small part of a 40 m tower),
so it is measured as usual. Only machine-kind detections are considered; a person or a car never
stands in for a tower. The result is reported, never dropped silently (``FrameResult.suppressed``).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Camera

NEAR_PLANE_M = 0.3
MIN_INSIDE = 0.35
MIN_COVER = 0.6
"""Chosen on traffic_far seeds 7 and 8 (tuning seeds, docs/evaluation.md), where the v0.2.1
detector calls the camera's own tower T7 a tower crane in almost every frame: those boxes have
41-65 % of their area on T7's body silhouette (the cross-arms are not in the body prisms) and
cover 84-93 % of its visible part. A machine in front of a tower covers a small share of it."""


def _prism_samples(prism, step: float) -> np.ndarray:
    """Points on a prism's edges: footprint rings at the bottom and top, and the vertical edges."""
    fp = np.asarray(prism.footprint, float)
    ring = []
    for a, b in zip(fp, np.roll(fp, -1, axis=0)):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        ring.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    ring = np.concatenate(ring)
    nz = max(2, int(np.ceil((prism.z_max - prism.z_min) / step)) + 1)
    zs = np.linspace(prism.z_min, prism.z_max, nz)
    rings = [np.column_stack([ring, np.full(len(ring), z)]) for z in (prism.z_min, prism.z_max)]
    verticals = [np.column_stack([np.repeat(fp, nz, axis=0), np.tile(zs, len(fp))])]
    return np.concatenate(rings + verticals)


@dataclass(frozen=True)
class Silhouette:
    tower_id: str
    mask: np.ndarray     # (H, W) bool: pixels the tower's body covers
    area: int

    def box_overlap(self, box) -> tuple[float, float]:
        """(share of the box on the silhouette, share of the silhouette inside the box)."""
        h, w = self.mask.shape
        x1, y1 = max(0, int(np.floor(box[0]))), max(0, int(np.floor(box[1])))
        x2, y2 = min(w, int(np.ceil(box[2]))), min(h, int(np.ceil(box[3])))
        if x2 <= x1 or y2 <= y1 or self.area == 0:
            return 0.0, 0.0
        on = int(self.mask[y1:y2, x1:x2].sum())
        return on / float((x2 - x1) * (y2 - y1)), on / float(self.area)


def tower_silhouettes(site, camera: Camera, step: float = 0.5) -> list[Silhouette]:
    """The silhouette of every tower with a visible part: the union of its body prisms' projected
    convex hulls, from edge samples in front of the camera (a prism partly behind the camera
    keeps its visible part)."""
    w, h = camera.size
    out = []
    for tower in site.towers:
        mask = np.zeros((h, w), np.uint8)
        for prism in tower.body:
            pts = _prism_samples(prism, step)
            uv, z = camera.project(pts)
            ok = (z > NEAR_PLANE_M) & np.all(np.isfinite(uv), axis=1)
            if ok.sum() < 3:
                continue
            hull = cv2.convexHull(np.clip(uv[ok], -4 * w, 5 * w).astype(np.float32))
            cv2.fillConvexPoly(mask, np.round(hull).astype(np.int32), 1)
        area = int(mask.sum())
        if area:
            out.append(Silhouette(tower.id, mask.astype(bool), area))
    return out


class SiteStructureFilter:
    """Tells which detections are the site's own towers (see the module docstring)."""

    def __init__(self, site, camera: Camera, min_inside: float = MIN_INSIDE, min_cover: float = MIN_COVER):
        self.silhouettes = tower_silhouettes(site, camera)
        self.min_inside, self.min_cover = min_inside, min_cover

    def tower_of(self, box, hazard: str) -> str | None:
        """The id of the site tower this detection is, or None."""
        if hazard != "machine":
            return None
        for s in self.silhouettes:
            inside, cover = s.box_overlap(box)
            if inside >= self.min_inside and cover >= self.min_cover:
                return s.tower_id
        return None
