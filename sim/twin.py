"""The twin: a scenario brought to life frame by frame — camera pose, actor poses, the rendered
picture, depth, instance mask and truth — and written as a recording.

The static scene is rendered once per camera pose (cached), so a fixed camera only pays for its
actors each frame; a swaying camera re-renders the scene.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from pipeline.camera import Camera, Intrinsics, Pose
from pipeline.site import load_site_text
from storage.recording import RecordingWriter

from . import actors as A
from .mesh import Lines, Mesh
from .raster import FrameBuffer, Rasterizer, camera_rays, mul
from .scenario import Scenario
from .scene import StaticLayer, StaticScene, sample_tex
from .truth import Clearance, object_truth
from .variation import camera_offsets, exposure_at, lighting, post_process

DEPTH_UNIT_M = 0.01
WARP_MARGIN = 12          # pixels of extra canvas around the base render for camera sway
WARP_MAX_DEG = 0.6        # sway beyond this re-renders the scene instead of resampling it


@dataclass
class RenderedFrame:
    index: int
    t: float
    image: np.ndarray          # uint8 BGR
    depth: np.ndarray          # float32 planar metres (inf = sky)
    ids: np.ndarray            # uint16 instance ids
    truth: dict


@dataclass
class PlacedActor:
    spec: object
    cls: str
    ident: int
    heading: float
    geom: A.Geometry
    key: tuple = ()
    origin: np.ndarray | None = None       # where the actor stands (site frame)


class Twin:
    def __init__(self, scenario: Scenario, seed: int = 0, size: tuple[int, int] | None = None) -> None:
        self.scenario = scenario
        self.seed = int(seed)
        self.size = tuple(size or scenario.size)
        self.site = load_site_text(scenario.site_text, str(scenario.site_path))
        # actors keep scenery away from their paths
        sc = replace(scenario.scenery, keep_clear=list(scenario.scenery.keep_clear))
        for a in scenario.actors:
            if a.cls not in A.FLYING:
                sc.keep_clear.append((a.path.rows[:, 1:3], A.REACH.get(a.cls, 8.0)))
        self.scene = StaticScene(self.site, sc, self.seed)
        self.light, self.sky = lighting(scenario.conditions)
        self.clearance = Clearance(self.site, self.scene.curves)
        rng = np.random.default_rng([self.seed, 3])
        self.styles = {a.ident: A.style_for(a.cls, rng, a.style) for a in scenario.actors}
        intr = self.site.camera.intrinsics.scaled(*self.size)
        self.intrinsics = intr
        self._static: dict[tuple, tuple[Rasterizer, StaticLayer]] = {}
        self._dist_cache: dict[tuple, dict] = {}
        self._base = None

    @property
    def n_frames(self) -> int:
        return self.scenario.n_frames

    def time_of(self, index: int) -> float:
        return index / self.scenario.fps

    # ---------------------------------------------------------------------------- state
    def camera_at(self, t: float) -> Camera:
        p = self.site.camera.pose
        dy, dp, dr = camera_offsets(self.scenario.conditions, self.scenario.bumps, t, self.seed)
        pose = Pose(p.position, p.yaw_deg + dy, p.pitch_deg + dp, p.roll_deg + dr)
        return Camera(self.intrinsics, pose)

    def actors_at(self, t: float) -> list[PlacedActor]:
        out = []
        for a in self.scenario.actors:
            if not (a.appear_s <= t < a.leave_s):
                continue
            x, y, h, travelled = a.path.at(t)
            joints = {k: s(t) for k, s in a.joints.items()}
            if a.cls == "person" and "walk" not in joints:
                joints["walk"] = travelled / 1.5 + a.phase
            if a.cls == "bird" and "flap" not in joints:
                joints["flap"] = t * 3.5 + a.phase
            z = float(self.site.ground.height(x, y))
            if a.cls in A.FLYING:
                z += a.altitude(t)
            geom = A.build(a.cls, joints, self.styles[a.ident])
            geom = A.place(geom, x, y, z, h, a.ident)
            key = (a.ident, round(x, 6), round(y, 6), round(z, 6), round(h, 6),
                   tuple(sorted((k, round(v, 6)) for k, v in joints.items())))
            out.append(PlacedActor(a, a.cls, a.ident, h, geom, key, np.array([x, y, z])))
        return out

    def clearance_of(self, pa: PlacedActor) -> dict:
        c = self._dist_cache.get(pa.key)
        if c is None:
            c = self.clearance.distances(pa.geom)
            if len(self._dist_cache) > 4096:
                self._dist_cache.clear()
            self._dist_cache[pa.key] = c
        return c

    def truth_at(self, t: float, ids: np.ndarray | None = None, placed=None) -> dict:
        placed = self.actors_at(t) if placed is None else placed
        objs = [object_truth(p.ident, p.cls, p.geom, p.heading, self.clearance_of(p), ids) for p in placed]
        return {"t": round(t, 6), "objects": objs}

    # ---------------------------------------------------------------------------- render
    def _static_for(self, cam: Camera) -> tuple[Rasterizer, StaticLayer]:
        p = cam.pose
        key = (round(p.yaw_deg, 9), round(p.pitch_deg, 9), round(p.roll_deg, 9))
        hit = self._static.get(key)
        if hit is None:
            r = Rasterizer(cam)
            layer = None
            if self.scenario.conditions.sway_deg > 0:
                layer = self._warped_static(r)
            if layer is None:
                layer = self.scene.render(r, self.light, self.sky)
            hit = (r, layer)
            if len(self._static) > 8:
                self._static.clear()
            self._static[key] = hit
        return hit

    def _base_static(self):
        """The scene rendered once from the unmoved camera on a canvas WARP_MARGIN pixels wider
        on every side (same lens: the principal point moves with the margin)."""
        if self._base is None:
            k = self.intrinsics
            m = WARP_MARGIN
            canvas = Intrinsics(k.width + 2 * m, k.height + 2 * m, k.fx, k.fy, k.cx + m, k.cy + m, k.dist)
            cam = Camera(canvas, self.site.camera.pose)
            r = Rasterizer(cam)
            self._base = (r, self.scene.render(r, self.light, self.sky))
        return self._base

    def _warped_static(self, r: Rasterizer) -> StaticLayer | None:
        """The static layer for a slightly rotated camera (sway) by resampling the base canvas
        along each pixel's true ray: colours bilinear, ids and masks nearest, depth converted to
        the new camera's planar depth, and ground depth recomputed exactly on the ground model.
        None if the camera turned too far for the canvas margin."""
        rb, base = self._base_static()
        Rrel = r.R_cw.T @ rb.R_cw          # output camera frame -> base camera frame (row vectors)
        ang = math.degrees(math.acos(float(np.clip((np.trace(Rrel) - 1) / 2, -1.0, 1.0))))
        if ang > WARP_MAX_DEG:
            return None
        d_out = camera_rays(r.camera)                      # (H*W, 3), output camera frame
        d_base = mul(d_out, r.R_cw.T @ rb.R_cw)            # same rays in the base camera frame
        uv, _ = rb.project_camera(d_base)
        H, W = r.H, r.W
        mx = uv[:, 0].astype(np.float32).reshape(H, W)
        my = uv[:, 1].astype(np.float32).reshape(H, W)
        fb0 = base.fb
        rgb = cv2.remap(fb0.rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        direct = cv2.remap(base.ground_direct, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        zb = cv2.remap(fb0.depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        ground = cv2.remap(base.ground.astype(np.uint8), mx, my, cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_REPLICATE).astype(bool)
        # base planar depth -> distance along the ray -> planar depth of the output camera
        with np.errstate(invalid="ignore"):
            depth = (zb.reshape(-1) / d_base[:, 2] * d_out[:, 2]).astype(np.float32)
        gd = self.scene.refine_ground_depth(r, np.where(ground.reshape(-1), depth, np.inf))
        g = ground.reshape(-1) & np.isfinite(gd)
        depth[g] = gd[g]
        fb = FrameBuffer(rgb, depth.reshape(H, W), np.zeros((H, W), np.uint16))
        return StaticLayer(fb, ground, np.where(ground[..., None], direct, 0).astype(np.float32))

    def render(self, index: int, with_truth: bool = True) -> RenderedFrame:
        t = self.time_of(index)
        cam = self.camera_at(t)
        r, layer = self._static_for(cam)
        fb = layer.fb.copy()
        placed = self.actors_at(t)
        if placed:
            mesh = Mesh.concat([p.geom.mesh for p in placed])
            lines = Lines.concat([p.geom.lines for p in placed])
            L = self.light
            if L.sun_dir[2] > 0.03 and float(np.max(L.sun_rgb)) > 0.05:
                cov = r.coverage(self.scene.shadow_mesh(mesh, L.sun_dir))
                if lines.n:
                    lc = r.line_coverage(self.scene.shadow_lines(lines, L.sun_dir)) * 0.8
                    shadow = np.maximum(cov.astype(np.float32), lc)
                else:
                    shadow = cov.astype(np.float32)
                fb.rgb -= layer.ground_direct * shadow[..., None]
            r.draw_mesh(fb, mesh, L)
            self._weather_actors(r, fb, placed)
            r.draw_lines(fb, lines, L)
        rng = np.random.default_rng([self.seed, index, 17])
        cond = self.scenario.conditions
        if cond.light_drift > 0:
            cond = replace(cond, exposure=exposure_at(cond, t, self.seed))
        image = post_process(fb.rgb, fb.depth, cond, rng)
        truth = self.truth_at(t, fb.ids, placed) if with_truth else {}
        if with_truth:
            for obj, p in zip(truth["objects"], placed):
                obj["occlusion"] = self._occlusion(r, p, fb.ids)
        if with_truth:
            truth["camera"] = {"yaw_deg": round(cam.pose.yaw_deg, 6), "pitch_deg": round(cam.pose.pitch_deg, 6),
                               "roll_deg": round(cam.pose.roll_deg, 6)}
        return RenderedFrame(index, t, image, fb.depth, fb.ids, truth)

    def _weather_actors(self, r: Rasterizer, fb, placed: list[PlacedActor]) -> None:
        """Surface texture on actor pixels, fixed to the actor's own frame so it moves with it:
        fine wear/dirt noise, and mud and grime darkening towards the ground."""
        flat = fb.ids.reshape(-1)
        pix = np.flatnonzero(flat)
        if pix.size == 0:
            return
        dirs, dz = r.pixel_rays()
        depth = fb.depth.reshape(-1)[pix].astype(float)
        P = r.centre + (depth / dz[pix])[:, None] * dirs[pix]
        gain = np.ones(pix.size, np.float32)
        ids = flat[pix]
        tex_a, tex_b = self.scene.tex[0], self.scene.tex[1]
        for p in placed:
            sel = ids == p.ident
            if not sel.any():
                continue
            R = A.heading_rotation(p.heading)
            local = (P[sel] - p.origin) @ R
            n1 = sample_tex(tex_a, local[:, 0] + 0.6 * local[:, 2], local[:, 1] - 0.4 * local[:, 2], 2.5)
            n2 = sample_tex(tex_b, local[:, 0] * 1.3 + local[:, 2], local[:, 1] + 0.8 * local[:, 2], 9.0)
            g = 1.0 + 0.05 * n1 + 0.04 * n2
            if p.cls not in A.FLYING and p.cls != "person":
                h = local[:, 2]
                g *= 1.0 - 0.22 * np.clip(1.0 - h / 1.2, 0.0, 1.0)
            gain[sel] = g
        rgb = fb.rgb.reshape(-1, 3)
        rgb[pix] *= gain[:, None]

    @staticmethod
    def _occlusion(r: Rasterizer, p: PlacedActor, ids: np.ndarray) -> float | None:
        """Share of the actor's in-image mesh pixels hidden by something in front (scenery or
        another actor); None when none of its mesh falls inside the image."""
        cov = r.coverage(p.geom.mesh)
        total = int(cov.sum())
        if total == 0:
            return None
        seen = int(np.count_nonzero(cov & (ids == p.ident)))
        return round(1.0 - seen / total, 4)

    # ---------------------------------------------------------------------------- output
    def write(self, out: str | Path, frames: int | None = None, with_depth: bool = False,
              with_masks: bool = False, overwrite: bool = True, t0: float = 1.7e9,
              progress: Callable[[int, int], None] | None = None,
              keep: Callable[[RenderedFrame], None] | None = None) -> dict:
        n = self.n_frames if frames is None else min(int(frames), self.n_frames) if frames > 0 else self.n_frames
        sc = self.scenario
        source = {"kind": "twin", "scenario": sc.name, "seed": self.seed, "size": list(self.size)}
        start = time.perf_counter()
        with RecordingWriter(out, fps=sc.fps, width=self.size[0], height=self.size[1],
                             site_text=self._site_text_for_size(), source=source,
                             depth_unit_m=DEPTH_UNIT_M, jpeg_quality=int(sc.conditions.jpeg_quality),
                             overwrite=overwrite) as w:
            for i in range(n):
                f = self.render(i)
                w.write(f.image, t0 + f.t, depth=f.depth if with_depth else None,
                        mask=f.ids if with_masks else None, truth=f.truth)
                if keep is not None:
                    keep(f)
                if progress is not None:
                    progress(i + 1, n)
        return {"frames": n, "seconds": time.perf_counter() - start}

    def _site_text_for_size(self) -> str:
        """The site file, with the camera block rescaled to the rendered size when it differs."""
        text = self.scenario.site_text
        k = self.site.camera.intrinsics
        if (k.width, k.height) == tuple(self.size):
            return text
        s = self.intrinsics
        import re
        repl = {"width": str(s.width), "height": str(s.height), "fx": repr(s.fx), "fy": repr(s.fy),
                "cx": repr(s.cx), "cy": repr(s.cy)}
        lines = text.splitlines()
        in_cam = False
        for i, line in enumerate(lines):
            st = line.strip()
            if st.startswith("["):
                in_cam = st == "[camera]"
                continue
            m = re.match(r"^(\s*)(width|height|fx|fy|cx|cy)(\s*=\s*)([^#]*)(#.*)?$", line)
            if in_cam and m:
                lines[i] = f"{m.group(1)}{m.group(2)}{m.group(3)}{repl[m.group(2)]}"
        return "\n".join(lines) + "\n"
