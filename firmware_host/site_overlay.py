"""Draw the site model (ground grid, towers, conductors with their sag envelope, keep-outs) into a
camera image: the operator's check that the calibrated pose matches what the camera sees."""
from __future__ import annotations

import cv2
import numpy as np

from pipeline.site import Site

COLOURS = {"phase": (0, 200, 255), "shield": (200, 200, 200), "envelope": (0, 120, 255),
           "tower": (60, 220, 60), "keepout": (255, 80, 255), "grid": (90, 90, 90)}


def _polyline(img: np.ndarray, site: Site, points: np.ndarray, colour, thickness: int = 1) -> None:
    uv, z = site.camera.project(points)
    w, h = site.camera.size
    # beyond about one image width outside the frame the lens polynomial is meaningless
    ok = (z > 0.5) & np.all(np.isfinite(uv), axis=1) & (np.abs(uv[:, 0] - w / 2) < 1.5 * w) \
        & (np.abs(uv[:, 1] - h / 2) < 1.5 * h)
    # split where points go behind the camera so no line jumps across the image
    runs = np.split(np.arange(len(points)), np.where(~ok)[0])
    for run in runs:
        run = run[ok[run]]
        if len(run) >= 2:
            pts = np.round(uv[run] * 16).astype(np.int32)
            cv2.polylines(img, [pts], False, colour, thickness, cv2.LINE_AA, shift=4)


def draw_site(site: Site, image: np.ndarray | None = None) -> np.ndarray:
    w, h = site.camera.size
    img = np.full((h, w, 3), 32, np.uint8) if image is None else image.copy()
    for y in np.arange(-100, 501, 25.0):
        xs = np.linspace(-150, 150, 121)
        line = np.stack([xs, np.full_like(xs, y), site.ground.height(xs, np.full_like(xs, y))], axis=1)
        _polyline(img, site, line, COLOURS["grid"])
    for x in np.arange(-150, 151, 25.0):
        ys = np.linspace(-100, 500, 241)
        line = np.stack([np.full_like(ys, x), ys, site.ground.height(np.full_like(ys, x), ys)], axis=1)
        _polyline(img, site, line, COLOURS["grid"])
    for tower in site.towers:
        for prism in tower.body:
            fp = np.vstack([prism.footprint, prism.footprint[:1]])
            for z in (prism.z_min, prism.z_max):
                _polyline(img, site, np.column_stack([fp, np.full(len(fp), z)]), COLOURS["tower"])
            for x, y in prism.footprint:
                _polyline(img, site, np.array([[x, y, prism.z_min], [x, y, prism.z_max]]), COLOURS["tower"])
        uv, z = site.camera.project(np.array([[*tower.position[:2], tower.position[2] + tower.height + 2]]))
        if z[0] > 0 and site.camera.in_image(uv)[0]:
            cv2.putText(img, tower.id, (int(uv[0, 0]), int(uv[0, 1])), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                        COLOURS["tower"], 1, cv2.LINE_AA)
    for c in site.conductors:
        for poly in c.envelope_polylines(max_spacing=2.0, n_curves=2):
            _polyline(img, site, poly, COLOURS["envelope"])
        _polyline(img, site, c.curve.sample(2.0), COLOURS[c.kind], 2)
    for k in site.keepouts:
        fp = np.vstack([k.prism.footprint, k.prism.footprint[:1]])
        for z in (k.prism.z_min, k.prism.z_max):
            _polyline(img, site, np.column_stack([fp, np.full(len(fp), z)]), COLOURS["keepout"])
    cv2.putText(img, f"{site.site_id}/{site.unit_id}  {site.voltage_kv:g} kV", (10, 24),
                cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 1, cv2.LINE_AA)
    return img
