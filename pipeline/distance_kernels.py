"""Compiled nearest-approach searches behind ``SiteDistances``' start-up index (numba).

An object's cloud is a few thousand points; in numpy the per-frame clearance queries cost
about forty array passes each, and the count of calls, not the arithmetic, set the time. These
loops measure each point against each element with branch and bound instead: a point goes on to
a conductor's segments only if its bounding-box distance can beat the best found so far, the
segments are passed over in blocks whose box cannot, and the scan along a curve stops where the
gap along the span alone exceeds it. The distances are the exact ones (the same formulas as ``point_segment_distance``, ``band_distance`` and
``Prism.distance``); ties go to the first point in row order, as the exact search takes them.

Compiled on first use and cached on disk (``NUMBA_CACHE_DIR``, else beside this file).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# A bound is compared with a little slack so that rounding can only make the search measure a
# pair it could have skipped, never skip one it needed.
_REL = 1e-9
_ABS = 1e-12


@njit(cache=True, nogil=True)
def _catenary_z(z1, C, s0, s):
    return z1 + 2.0 * C * math.sinh((s / 2.0 - s0) / C) * math.sinh(s / (2.0 * C))


@njit(cache=True, nogil=True)
def wires_nearest(q, starts, ends, origin, u, woff, curve_start, curve_end, smin, smax, zmin, zmax,
                  vstart, vend, vs, seg_a, seg_ab, seg_ab2, seg_zlo, seg_zhi,
                  block_start, block_end, block_seg, block_slo, block_shi, block_zlo, block_zhi,
                  has_band, b_p1, b_u, b_span, b_C, b_s0, b_zlo, b_zhi,
                  out_row, out_d, out_p):
    """Per group g (rows starts[g]:ends[g] of q) and conductor c: the nearest point's row (in
    the group), its distance and the conductor's closest point, over the conductor's polylines
    (segments v → v + 1 of each curve's vertices, sorted along the span coordinate vs) and its
    envelope sheet where it has one. Row −1 where the group had no point.

    A curve's segments are scanned in blocks (curve k's blocks block_start[k]:block_end[k], block
    b's first segment block_seg[b], its span and height ranges): a block whose box cannot beat
    the best so far is passed over whole, and the scan stops at the first block that the gap
    along the span alone rules out."""
    G = starts.shape[0]
    C = origin.shape[0]
    for g in range(G):
        for c in range(C):
            best2 = np.inf
            brow, bseg, bt = -1, -1, 0.0
            band_d, band_row, band_s = np.inf, -1, 0.0
            ux, uy = u[c, 0], u[c, 1]
            for i in range(starts[g], ends[g]):
                px, py, pz = q[i, 0], q[i, 1], q[i, 2]
                if has_band[c]:
                    rx, ry = px - b_p1[c, 0], py - b_p1[c, 1]
                    ob = abs(rx * -b_u[c, 1] + ry * b_u[c, 0])
                    if ob < band_d and pz >= b_zlo[c] and pz <= b_zhi[c]:
                        sb = rx * b_u[c, 0] + ry * b_u[c, 1]
                        if sb >= 0.0 and sb <= b_span[c]:
                            if (pz >= _catenary_z(b_p1[c, 2], b_C[c, 0], b_s0[c, 0], sb)
                                    and pz <= _catenary_z(b_p1[c, 2], b_C[c, 1], b_s0[c, 1], sb)):
                                band_d, band_row, band_s = ob, i, sb
                cut = best2
                if band_d < np.inf:
                    bb = band_d * (1.0 + _REL)
                    cut = min(cut, bb * bb)
                cut = cut * (1.0 + _REL) + _ABS
                rx, ry = px - origin[c, 0], py - origin[c, 1]
                s = rx * ux + ry * uy
                wl = max(abs(rx * -uy + ry * ux) - woff[c], 0.0)
                wl2 = wl * wl
                if wl2 > cut:
                    continue
                # this point's nearest segment (ties to the lowest curve, then segment)
                pbest2, pcurve, pseg, pt = np.inf, -1, -1, 0.0
                for k in range(curve_start[c], curve_end[c]):
                    sg = max(smin[k] - s, s - smax[k], 0.0)
                    zg = max(zmin[k] - pz, pz - zmax[k], 0.0)
                    if sg * sg + wl2 + zg * zg > cut:
                        continue
                    lo, hi = block_start[k], block_end[k] - 1          # blocks lo..hi
                    jb = lo + np.searchsorted(block_slo[lo:hi + 1], s, side="right") - 1
                    jb = min(max(jb, lo), hi)
                    for direction in (1, -1):
                        b = jb if direction == 1 else jb - 1
                        while lo <= b <= hi:
                            sg = max(block_slo[b] - s, s - block_shi[b], 0.0)
                            if sg * sg + wl2 > cut:
                                break
                            zg = max(block_zlo[b] - pz, pz - block_zhi[b], 0.0)
                            if sg * sg + wl2 + zg * zg <= cut:
                                v_end = block_seg[b + 1] if b < hi else vend[k] - 1
                                for v in range(block_seg[b], v_end):
                                    sg = max(vs[v] - s, s - vs[v + 1], 0.0)
                                    zg = max(seg_zlo[v] - pz, pz - seg_zhi[v], 0.0)
                                    if sg * sg + wl2 + zg * zg > cut:
                                        continue
                                    ax, ay, az = px - seg_a[v, 0], py - seg_a[v, 1], pz - seg_a[v, 2]
                                    bx, by, bz = seg_ab[v, 0], seg_ab[v, 1], seg_ab[v, 2]
                                    t = (ax * bx + ay * by + az * bz) / seg_ab2[v]
                                    t = min(max(t, 0.0), 1.0)
                                    ax -= t * bx
                                    ay -= t * by
                                    az -= t * bz
                                    d2 = ax * ax + ay * ay + az * az
                                    if d2 < pbest2 or (d2 == pbest2 and (k, v) < (pcurve, pseg)):
                                        pbest2, pcurve, pseg, pt = d2, k, v, t
                                        cut = min(cut, pbest2 * (1.0 + _REL) + _ABS)
                            b += direction
                if pcurve >= 0 and pbest2 < best2:
                    best2, brow, bseg, bt = pbest2, i, pseg, pt
            d = math.sqrt(best2) if brow >= 0 else np.inf
            if band_row >= 0 and band_d < d:
                out_row[g, c] = band_row - starts[g]
                out_d[g, c] = band_d
                out_p[g, c, 0] = b_p1[c, 0] + band_s * b_u[c, 0]
                out_p[g, c, 1] = b_p1[c, 1] + band_s * b_u[c, 1]
                out_p[g, c, 2] = q[band_row, 2]
            elif brow >= 0:
                out_row[g, c] = brow - starts[g]
                out_d[g, c] = d
                for a in range(3):
                    out_p[g, c, a] = seg_a[bseg, a] + bt * seg_ab[bseg, a]
            else:
                out_row[g, c] = -1
                out_d[g, c] = np.inf
                for a in range(3):
                    out_p[g, c, a] = np.nan


@njit(cache=True, nogil=True)
def _prism(px, py, pz, j, a, e, e2, inv_slope, pstart, z_lo, z_hi):
    """Distance from a point to prism j (0 inside), as ``Prism.distance``; with the footprint's
    nearest edge and its parameter, and whether the point is over the footprint."""
    crossings = 0
    best2, kbest, tbest = np.inf, -1, 0.0
    for k in range(pstart[j], pstart[j + 1]):
        rx, ry = px - a[k, 0], py - a[k, 1]
        t = (rx * e[k, 0] + ry * e[k, 1]) / e2[k]
        t = min(max(t, 0.0), 1.0)
        dx, dy = rx - t * e[k, 0], ry - t * e[k, 1]
        d2 = dx * dx + dy * dy
        if d2 < best2:
            best2, kbest, tbest = d2, k, t
        if (a[k, 1] > py) != (a[k, 1] + e[k, 1] > py):
            if px < a[k, 0] + ry * inv_slope[k]:
                crossings += 1
    inside = crossings % 2 == 1
    dh = 0.0 if inside else math.sqrt(best2)
    dz = max(z_lo[j] - pz, pz - z_hi[j], 0.0)
    return math.hypot(dh, dz), kbest, tbest, inside


@njit(cache=True, nogil=True)
def _box_lb(px, py, pz, lo, hi):
    gx = max(lo[0] - px, px - hi[0], 0.0)
    gy = max(lo[1] - py, py - hi[1], 0.0)
    gz = max(lo[2] - pz, pz - hi[2], 0.0)
    return math.sqrt(gx * gx + gy * gy + gz * gz)


@njit(cache=True, nogil=True)
def solids_nearest(q, starts, ends, a, e, e2, inv_slope, pstart, z_lo, z_hi, p_lo, p_hi,
                   estart, e_lo, e_hi, out_row, out_d, out_p):
    """Per group g and solid (a tower's or keep-out's prisms estart[s]:estart[s + 1]): the
    nearest point's row (in the group), its distance (0 inside) and the solid's closest point:
    the first nearest prism's, over the footprint when the point is above or below it."""
    G = starts.shape[0]
    S = estart.shape[0] - 1
    for g in range(G):
        for sd in range(S):
            best, brow = np.inf, -1
            for i in range(starts[g], ends[g]):
                px, py, pz = q[i, 0], q[i, 1], q[i, 2]
                cut = best * (1.0 + _REL) + _ABS
                if _box_lb(px, py, pz, e_lo[sd], e_hi[sd]) > cut:
                    continue
                d = np.inf
                for j in range(estart[sd], estart[sd + 1]):
                    if _box_lb(px, py, pz, p_lo[j], p_hi[j]) > min(d, best) * (1.0 + _REL) + _ABS:
                        continue
                    dj = _prism(px, py, pz, j, a, e, e2, inv_slope, pstart, z_lo, z_hi)[0]
                    if dj < d:
                        d = dj
                if d < best:
                    best, brow = d, i
            out_row[g, sd] = brow - starts[g] if brow >= 0 else -1
            if brow < 0:
                out_d[g, sd] = np.inf
                out_p[g, sd, 0] = out_p[g, sd, 1] = out_p[g, sd, 2] = np.nan
                continue
            px, py, pz = q[brow, 0], q[brow, 1], q[brow, 2]
            d, jb, kb, tb, ib = np.inf, -1, -1, 0.0, False
            for j in range(estart[sd], estart[sd + 1]):
                dj, k, t, inside = _prism(px, py, pz, j, a, e, e2, inv_slope, pstart, z_lo, z_hi)
                if dj < d:
                    d, jb, kb, tb, ib = dj, j, k, t, inside
            out_d[g, sd] = d
            out_p[g, sd, 2] = min(max(pz, z_lo[jb]), z_hi[jb])
            if ib:
                out_p[g, sd, 0], out_p[g, sd, 1] = px, py
            else:
                out_p[g, sd, 0] = a[kb, 0] + tb * e[kb, 0]
                out_p[g, sd, 1] = a[kb, 1] + tb * e[kb, 1]
