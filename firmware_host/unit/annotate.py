"""What an operator looks at: frames with boxes, the 3D segment from each hazard to its nearest
conductor, d ± σ labels coloured by level, and the distance-over-time chart (OpenCV only)."""
from __future__ import annotations

import cv2
import numpy as np

from pipeline.camera import Camera
from pipeline.events import Level
from pipeline.perception import FrameResult

LEVEL_COLOURS = {Level.NONE: (90, 200, 90), Level.NOTICE: (0, 220, 255), Level.WARNING: (0, 140, 255),
                 Level.ALARM: (0, 0, 255)}


def annotate(image: np.ndarray, result: FrameResult, camera: Camera, levels: dict[int, Level],
             unit_level: Level) -> np.ndarray:
    out = image.copy()
    for obj in result.objects:
        x1, y1, x2, y2 = (int(round(v)) for v in obj.detection.box)
        level = levels.get(obj.track_id, Level.NONE) if obj.track_id is not None else Level.NONE
        colour = LEVEL_COLOURS[level]
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 1, cv2.LINE_AA)
        near = obj.clearance.nearest if obj.clearance is not None else None
        if near is None:
            label = f"{obj.detection.class_name} ({obj.skipped or 'no range'})"
        else:
            seg = np.array([near.point_object, near.point_element])
            uv, z = camera.project(seg)
            if np.all(z > 0) and np.all(np.isfinite(uv)):
                p = np.round(uv * 16).astype(np.int32)
                cv2.line(out, tuple(p[0]), tuple(p[1]), colour, 1, cv2.LINE_AA, shift=4)
                cv2.circle(out, tuple(p[1]), 2 * 16, colour, 1, cv2.LINE_AA, shift=4)
            tid = f"#{obj.track_id} " if obj.track_id is not None else ""
            label = f"{tid}{obj.detection.class_name} {near.distance_m:.1f}±{near.sigma_m:.1f} m>{near.element_id}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        ty = max(th + 2, y1 - 3)
        cv2.rectangle(out, (x1, ty - th - 2), (x1 + tw + 2, ty + 2), (0, 0, 0), -1)
        cv2.putText(out, label, (x1 + 1, ty), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    banner = f"seq {result.seq}  unit {unit_level.name}"
    if result.faults:
        banner += "  " + ",".join(result.faults)
    cv2.rectangle(out, (0, 0), (out.shape[1], 16), (0, 0, 0), -1)
    cv2.putText(out, banner, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, LEVEL_COLOURS[unit_level], 1, cv2.LINE_AA)
    return out


def distance_chart(times: np.ndarray, series: dict[str, tuple[np.ndarray, np.ndarray | None]],
                   thresholds: dict[str, float], size: tuple[int, int] = (960, 360),
                   title: str = "") -> np.ndarray:
    """Distance over time: each series is (d, σ or None); NaN gaps break the line. Threshold
    lines dashed and labelled."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 28, 36
    t = np.asarray(times, dtype=float)
    if len(t) == 0:
        return img
    all_d = np.concatenate([np.asarray(d, float) for d, _ in series.values()] + [np.array(list(thresholds.values()))])
    finite = all_d[np.isfinite(all_d)]
    d_max = float(np.clip(np.percentile(finite, 98) * 1.15 if len(finite) else 10.0, 5.0, 200.0))
    t0, t1 = float(t.min()), float(max(t.max(), t.min() + 1e-3))

    def px(tt, dd):
        x = left + (np.asarray(tt) - t0) / (t1 - t0) * (w - left - right)
        y = h - bottom - np.clip(np.asarray(dd), 0, d_max) / d_max * (h - top - bottom)
        return x, y

    for k in range(0, 6):
        d = d_max * k / 5
        _, y = px(t0, d)
        cv2.line(img, (left, int(y)), (w - right, int(y)), (230, 230, 230), 1)
        cv2.putText(img, f"{d:.0f}", (8, int(y) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
    for k in range(0, 6):
        tt = t0 + (t1 - t0) * k / 5
        x, _ = px(tt, 0)
        cv2.putText(img, f"{tt - t0:.0f}s", (int(x) - 10, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1,
                    cv2.LINE_AA)
    th_colours = {"alarm": (0, 0, 255), "warning": (0, 140, 255), "notice": (0, 200, 230)}
    for name, d in thresholds.items():
        _, y = px(t0, d)
        for xs in range(left, w - right, 12):
            cv2.line(img, (xs, int(y)), (min(xs + 6, w - right), int(y)), th_colours.get(name, (120, 120, 120)), 1)
        cv2.putText(img, f"{name} {d:.1f} m", (w - right - 110, int(y) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    th_colours.get(name, (120, 120, 120)), 1, cv2.LINE_AA)
    palette = [(200, 80, 0), (0, 120, 0), (120, 0, 160), (0, 90, 200), (60, 60, 60)]
    for i, (name, (d, s)) in enumerate(series.items()):
        colour = palette[i % len(palette)]
        d = np.asarray(d, float)
        if s is not None:
            s = np.asarray(s, float)
            for lo_hi in (d - 2 * s, d + 2 * s):
                _draw_series(img, *px(t, lo_hi), tuple(int(c * 0.4 + 153) for c in colour))
        _draw_series(img, *px(t, d), colour, 2)
        cv2.putText(img, name, (left + 8 + 140 * i, top + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    if title:
        cv2.putText(img, title, (left, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _draw_series(img, x, y, colour, thickness: int = 1) -> None:
    ok = np.isfinite(x) & np.isfinite(y)
    for run in np.split(np.arange(len(x)), np.where(~ok)[0]):
        run = run[ok[run]]
        if len(run) >= 2:
            pts = np.round(np.column_stack([x[run], y[run]]) * 16).astype(np.int32)
            cv2.polylines(img, [pts], False, colour, thickness, cv2.LINE_AA, shift=4)
        elif len(run) == 1:
            cv2.circle(img, (int(x[run[0]]), int(y[run[0]])), 1, colour, -1)
