"""Conditions and their effect on the picture: light and sky per time of day (day, dusk, night
under IR), then per frame haze/fog by depth, rain streaks, exposure, blur, sensor noise and IR
blooming; camera sway and bumps; and random conditions for training sets. All randomness comes
from numpy Generators seeded by (seed, frame), so a frame depends only on its seed and number.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .raster import Light
from .scenario import Bump, Conditions
from .scene import Sky, sun_direction


def lighting(c: Conditions) -> tuple[Light, Sky]:
    if c.time_of_day == "night_ir":
        light = Light(sun_dir=np.array([0.2, 0.3, 0.9]), sun_rgb=np.zeros(3),
                      ambient_rgb=np.array([0.03, 0.03, 0.03]), headlight=0.8, headlight_ref_m=110.0)
        sky = Sky(np.array([0.06, 0.06, 0.07]), np.array([0.02, 0.02, 0.025]), np.array([0.09, 0.09, 0.09]))
        return light, sky
    if c.time_of_day == "dusk":
        el = min(c.sun_elevation_deg, 8.0)
        light = Light(sun_dir=sun_direction(c.sun_azimuth_deg, el), sun_rgb=np.array([0.95, 0.58, 0.32]),
                      ambient_rgb=np.array([0.22, 0.20, 0.27]))
        sky = Sky(np.array([0.92, 0.62, 0.42]), np.array([0.25, 0.32, 0.55]), np.array([0.75, 0.55, 0.50]))
        return light, sky
    el = c.sun_elevation_deg
    wet = float(np.clip(c.rain, 0.0, 1.0))
    # rain comes with overcast: weaker direct sun, greyer sky
    light = Light(sun_dir=sun_direction(c.sun_azimuth_deg, el),
                  sun_rgb=np.array([1.0, 0.96, 0.88]) * 0.85 * (1.0 - 0.7 * wet),
                  ambient_rgb=np.array([0.36, 0.40, 0.47]) * (1.0 + 0.15 * wet))
    grey = np.array([0.62, 0.64, 0.67])
    sky = Sky(np.array([0.80, 0.85, 0.92]) * (1 - wet) + grey * wet,
              np.array([0.36, 0.55, 0.86]) * (1 - wet) + grey * 0.85 * wet,
              np.array([0.96, 0.96, 0.97]) * (1 - 0.35 * wet))
    return light, sky


def haze_color(c: Conditions) -> np.ndarray:
    if c.time_of_day == "night_ir":
        return np.array([0.07, 0.07, 0.07], np.float32)
    if c.time_of_day == "dusk":
        return np.array([0.75, 0.62, 0.55], np.float32)
    return np.array([0.80, 0.83, 0.86], np.float32)


def camera_offsets(c: Conditions, bumps: list[Bump], t: float, seed: int) -> tuple[float, float, float]:
    """(d_yaw, d_pitch, d_roll) in degrees at time t: sway (a sum of slow sinusoids with seeded
    phases, like a pole in wind) plus every bump that has happened (a step)."""
    dy = dp = dr = 0.0
    if c.sway_deg > 0:
        rng = np.random.default_rng([seed, 991])
        ph = rng.random(6) * 2 * np.pi
        f = c.sway_hz
        w = 2 * np.pi * t
        dy = c.sway_deg * (0.7 * math.sin(w * f + ph[0]) + 0.3 * math.sin(w * f * 2.3 + ph[1]))
        dp = c.sway_deg * (0.6 * math.sin(w * f * 0.8 + ph[2]) + 0.4 * math.sin(w * f * 1.9 + ph[3]))
        dr = 0.3 * c.sway_deg * math.sin(w * f * 1.3 + ph[4])
    for b in bumps:
        if t >= b.t:
            # a knock settles within 0.3 s (damped ring)
            k = t - b.t
            ring = math.exp(-k / 0.12) * math.cos(2 * np.pi * 6.0 * k)
            s = 1.0 + 0.4 * ring
            dy += b.yaw_deg * s
            dp += b.pitch_deg * s
            dr += b.roll_deg * s
    return dy, dp, dr


def exposure_at(c: Conditions, t: float, seed: int) -> float:
    """Exposure at time t: the set exposure, slowly modulated by ``light_drift`` (clouds passing
    the sun) with seeded phases."""
    if c.light_drift <= 0:
        return c.exposure
    ph = np.random.default_rng([seed, 577]).random(2) * 2 * np.pi
    w = 2 * np.pi * t
    m = 0.65 * math.sin(w / 37.0 + ph[0]) + 0.35 * math.sin(w / 11.0 + ph[1])
    return float(c.exposure * (1.0 + c.light_drift * m))


def post_process(rgb: np.ndarray, depth: np.ndarray, c: Conditions, rng: np.random.Generator) -> np.ndarray:
    """Linear float RGB (H, W, 3) -> uint8 BGR with the frame's weather and sensor effects."""
    img = rgb
    if c.haze > 0 or c.time_of_day != "night_ir":
        # aerial perspective always (visibility ~ 12 km), plus haze/fog down to ~150 m
        vis = 12000.0 * (1 - c.haze) ** 2 + 150.0 * c.haze
        with np.errstate(over="ignore", invalid="ignore"):
            f = 1.0 - np.exp(np.minimum(depth, np.float32(1e5)) * np.float32(-3.0 / vis))
        if c.haze > 0:
            f[~np.isfinite(depth)] = min(1.0, 0.5 + c.haze)
        else:
            f[~np.isfinite(depth)] = 0.0
        f = f[..., None]
        img = img + (haze_color(c) - img) * f
    if c.rain > 0:
        h, w = depth.shape
        layer = np.zeros((h, w), np.float32)
        n = int(c.rain * h * w / 900)
        x = rng.uniform(0, w, n)
        y = rng.uniform(0, h, n)
        L = rng.uniform(6, 18, n) * h / 360
        dx = 0.25 * L
        for i in range(n):
            cv2.line(layer, (int(x[i]), int(y[i])), (int(x[i] + dx[i]), int(y[i] + L[i])), 1.0, 1, cv2.LINE_AA)
        layer = cv2.GaussianBlur(layer, (0, 0), 0.7)
        img = img * (1 - 0.12 * c.rain) + (0.35 * c.rain * layer)[..., None]
    img = img * c.exposure
    if c.time_of_day == "night_ir":
        grey = np.einsum("ijk,k->ij", img, np.array([0.3, 0.59, 0.11], np.float32))
        grey = np.clip(grey * 1.6, 0, None)
        bright = np.clip(grey - 0.75, 0, None)
        if bright.any():
            grey = grey + 0.8 * cv2.GaussianBlur(bright, (0, 0), 4.0)
        img = np.repeat(grey[..., None], 3, axis=2)
    if c.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), c.blur)
    noise = c.noise * (3.0 if c.time_of_day == "night_ir" else (1.6 if c.time_of_day == "dusk" else 1.0))
    if noise > 0:
        img = img + noise * _noise_frame(img.shape, rng)
    np.maximum(img, 0.0, out=img)
    out = cv2.convertScaleAbs(img, alpha=255.0)
    return cv2.cvtColor(out, cv2.COLOR_RGB2BGR)


_NOISE_BANK: dict[tuple, list[np.ndarray]] = {}


def _noise_frame(shape: tuple, rng: np.random.Generator) -> np.ndarray:
    """Sensor noise for one frame: one of a few fixed fields (luma-heavy, a little chroma),
    shifted by a random offset — as random per frame as needed, at a fraction of the cost of
    drawing fresh normals."""
    bank = _NOISE_BANK.get(shape)
    if bank is None:
        g = np.random.default_rng(12345)
        bank = []
        for _ in range(4):
            luma = g.standard_normal(shape[:2] + (1,), dtype=np.float32)
            chroma = g.standard_normal(shape, dtype=np.float32) * 0.4
            bank.append(np.ascontiguousarray(luma + chroma))
        _NOISE_BANK.clear()
        _NOISE_BANK[shape] = bank
    k = int(rng.integers(len(bank)))
    dy = int(rng.integers(shape[0]))
    dx = int(rng.integers(shape[1]))
    return np.roll(bank[k], (dy, dx), axis=(0, 1))


def random_conditions(rng: np.random.Generator) -> Conditions:
    tod = rng.choice(["day", "day", "day", "dusk", "night_ir"])
    return Conditions(
        time_of_day=str(tod),
        sun_azimuth_deg=float(rng.uniform(0, 360)),
        sun_elevation_deg=float(rng.uniform(15, 65) if tod == "day" else rng.uniform(2, 8)),
        haze=float(rng.choice([0.0, 0.0, rng.uniform(0.05, 0.6)])),
        rain=float(rng.choice([0.0, 0.0, 0.0, rng.uniform(0.2, 1.0)])),
        noise=float(rng.uniform(0.004, 0.025)),
        blur=float(rng.choice([0.0, rng.uniform(0.3, 1.2)])),
        exposure=float(rng.uniform(0.8, 1.2)),
        jpeg_quality=int(rng.integers(60, 96)),
        sway_deg=float(rng.choice([0.0, rng.uniform(0.02, 0.2)])),
        sway_hz=float(rng.uniform(0.1, 0.6)),
    )
