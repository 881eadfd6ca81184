"""Contact sheet: a grid of frames with every actor's truth box, class and true distance drawn,
so a person can see at a glance what a scenario (or a recording) shows."""
from __future__ import annotations

import cv2
import numpy as np


def _color(d: float | None) -> tuple[int, int, int]:
    if d is None:
        return (200, 200, 200)
    if d < 2.0:
        return (40, 40, 255)        # BGR red
    if d < 5.0:
        return (0, 150, 255)        # orange
    return (60, 220, 60)            # green


def annotate(image: np.ndarray, truth: dict, scale: float = 1.0) -> np.ndarray:
    """Copy of a BGR frame with truth boxes, labels and key points (coordinates scaled)."""
    img = image.copy()
    font = cv2.FONT_HERSHEY_SIMPLEX
    fs = 0.34
    taken: list[tuple[int, int, int, int]] = []
    H, W = img.shape[:2]

    def free(r):
        return all(r[2] <= t[0] or r[0] >= t[2] or r[3] <= t[1] or r[1] >= t[3] for t in taken)

    objs = sorted(truth.get("objects", []), key=lambda o: (o.get("box2d") or [0, 0])[1])
    for o in objs:
        n = o.get("nearest")
        d = n["distance"] if n else None
        col = _color(d)
        b = o.get("box2d")
        if not b:
            continue
        x1, y1, x2, y2 = (int(round(v * scale)) for v in b)
        cv2.rectangle(img, (x1, y1), (max(x2, x1 + 1), max(y2, y1 + 1)), col, 1, cv2.LINE_AA)
        label = f"{o['class']} {d:.1f}m>{n['element']}" if n else o["class"]
        (tw, th), _ = cv2.getTextSize(label, font, fs, 1)
        tx = min(max(0, x1), W - tw - 1)
        # first free slot: above the box, below it, then further up or down
        cands = [y1 - 3, y2 + th + 3] + [y1 - 3 - k * (th + 4) for k in range(1, 6)] + \
                [y2 + th + 3 + k * (th + 4) for k in range(1, 6)]
        ty = next((c for c in cands if th + 2 <= c <= H - 2 and free((tx - 1, c - th - 2, tx + tw + 1, c + 2))),
                  max(th + 2, y1 - 3))
        rect = (tx - 1, ty - th - 2, tx + tw + 1, ty + 2)
        taken.append(rect)
        if ty < y1:
            cv2.line(img, (tx + 2, ty + 2), (min(max(x1, tx + 2), x2), y1), col, 1)
        cv2.rectangle(img, rect[:2], rect[2:], (0, 0, 0), -1)
        cv2.putText(img, label, (tx, ty), font, fs, col, 1, cv2.LINE_AA)
    return img


def contact_sheet(frames: list[tuple[np.ndarray, dict, float]], columns: int = 3,
                  tile_width: int = 320, title: str = "") -> np.ndarray:
    """frames: (BGR image, truth, t seconds). Returns one BGR image."""
    if not frames:
        raise ValueError("no frames for the contact sheet")
    tiles = []
    for img, truth, t in frames:
        h, w = img.shape[:2]
        s = tile_width / w
        small = cv2.resize(img, (tile_width, int(round(h * s))), interpolation=cv2.INTER_AREA)
        small = annotate(small, truth, s)
        objs = truth.get("objects", [])
        near = [o["nearest"]["distance"] for o in objs if o.get("nearest")]
        head = f"t={t:5.1f}s  " + (f"min d={min(near):.2f} m" if near else "no actors")
        cv2.rectangle(small, (0, 0), (tile_width, 13), (0, 0, 0), -1)
        cv2.putText(small, head, (3, 10), cv2.FONT_HERSHEY_SIMPLEX, 0.34, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(small)
    th, tw = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * th + (18 if title else 0), columns * tw, 3), np.uint8)
    y0 = 18 if title else 0
    if title:
        cv2.putText(sheet, title, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[y0 + r * th:y0 + (r + 1) * th, c * tw:(c + 1) * tw] = tile
    return sheet


def pick_frames(n_frames: int, count: int, must: int | None = None) -> list[int]:
    """``count`` frames spread over the recording; ``must`` (e.g. the closest approach) replaces
    the nearest of them."""
    if n_frames <= count:
        return list(range(n_frames))
    picks = [int(round(v)) for v in np.linspace(0, n_frames - 1, count)]
    if must is not None and 0 <= must < n_frames and must not in picks:
        k = int(np.argmin([abs(p - must) for p in picks]))
        picks[k] = must
    return sorted(set(picks))


def encode_png(sheet: np.ndarray, max_bytes: int | None = 300_000) -> bytes:
    """PNG bytes of the sheet; if over max_bytes, colours are quantised (6, 5, then 4 bits per
    channel) until it fits, so previews stay small enough to commit."""
    for bits in (8, 6, 5, 4, 3):
        q = sheet if bits == 8 else ((sheet >> (8 - bits)) << (8 - bits)) + (1 << (7 - bits))
        ok, buf = cv2.imencode(".png", q, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if not ok:
            raise ValueError("PNG encoding failed")
        if max_bytes is None or len(buf) <= max_bytes:
            break
    return buf.tobytes()
