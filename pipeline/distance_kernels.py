"""Compiled nearest-approach searches behind ``SiteDistances``' start-up index (numba).

An object's cloud is a few thousand points; in numpy the per-frame clearance queries cost
about forty array passes each, and the count of calls, not the arithmetic, set the time. These
loops measure each point against each element with branch and bound instead: a point goes on to
a conductor's segments only if a lower bound on its distance (from a grid of the conductor's
plane built at start-up, or a bounding box) can beat the best found so far, the segments are
passed over in blocks whose box cannot, and the scan along a curve stops where the gap along the
span alone exceeds it. The distances are the exact ones (the same formulas as ``point_segment_distance``, ``band_distance`` and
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
def _point_nearest(px, py, pz, s, wl2, cut, k0, k1, smin, smax, zmin, zmax, vend, vs, seg_a, seg_ab,
                   seg_ab2, seg_zlo, seg_zhi, block_start, block_end, block_seg, block_slo, block_shi,
                   block_zlo, block_zhi):
    """One point's nearest segment of curves k0 … k1 − 1 among those that can come within
    √cut: (squared distance, curve, segment, parameter); curve −1 when none can. Ties go to the
    lowest curve, then segment."""
    pbest2, pcurve, pseg, pt = np.inf, -1, -1, 0.0
    for k in range(k0, k1):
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
    return pbest2, pcurve, pseg, pt


@njit(cache=True, nogil=True)
def fill_plane_bounds(out, s0, z0, cell, origin, u, woff, k0, k1, smin, smax, zmin, zmax, vend, vs, seg_a,
                      seg_ab, seg_ab2, seg_zlo, seg_zhi, block_start, block_end, block_seg, block_slo,
                      block_shi, block_zlo, block_zhi):
    """``out[i, j]``: a lower bound on the in-plane distance from any point of the cell
    [s0 + i·cell, s0 + (i + 1)·cell) × [z0 + j·cell, …) to the polylines k0 … k1 − 1 of the
    conductor whose plane runs from ``origin`` along ``u``: the search's distance from the cell's
    centre on the plane, less the vertices' largest offset from it (``woff``) and half the cell's
    diagonal (and a little for rounding), never more than the float32 it is stored in."""
    ns, nz = out.shape
    half = 0.5 * cell * math.sqrt(2.0)
    for i in range(ns):
        s = s0 + (i + 0.5) * cell
        px, py = origin[0] + s * u[0], origin[1] + s * u[1]
        for j in range(nz):
            z = z0 + (j + 0.5) * cell
            d2 = _point_nearest(px, py, z, s, 0.0, np.inf, k0, k1, smin, smax, zmin, zmax, vend, vs, seg_a,
                                seg_ab, seg_ab2, seg_zlo, seg_zhi, block_start, block_end, block_seg,
                                block_slo, block_shi, block_zlo, block_zhi)[0]
            d = math.sqrt(d2)
            lb = max(d - woff - half - 1e-9 * (1.0 + d), 0.0)
            f = np.float32(lb)
            if f > lb:
                f = np.nextafter(f, np.float32(0.0))
            out[i, j] = f


@njit(cache=True, nogil=True)
def wires_nearest(q, starts, ends, origin, u, woff, curve_start, curve_end, smin, smax, zmin, zmax,
                  vstart, vend, vs, seg_a, seg_ab, seg_ab2, seg_zlo, seg_zhi,
                  block_start, block_end, block_seg, block_slo, block_shi, block_zlo, block_zhi,
                  has_band, b_p1, b_u, b_span, b_C, b_s0, b_zlo, b_zhi,
                  g_s0, g_z0, g_ns, g_nz, g_off, g_cell, grid,
                  out_row, out_d, out_p):
    """Per group g (rows starts[g]:ends[g] of q) and conductor c: the nearest point's row (in
    the group), its distance and the conductor's closest point, over the conductor's polylines
    (segments v → v + 1 of each curve's vertices, sorted along the span coordinate vs) and its
    envelope sheet where it has one. Row −1 where the group had no point.

    Two passes over a group's points. The first measures the sheet and gives each point a
    lower bound on its distance to the polylines: its offset from their plane, beyond their
    own, in quadrature with the in-plane bound of its cell of conductor c's start-up grid
    (``fill_plane_bounds``: cells of g_cell metres from (g_s0[c], g_z0[c]), g_ns[c] × g_nz[c]
    of them at grid[g_off[c]:]), or of the curves' bounding boxes off the grid. The point with
    the least bound is measured exactly; the second pass measures, in row order, only the
    points whose bound does not exceed the best so far, that distance and the sheet's, nor a
    tighter one taken then: the cell centre's distance less the point's own distance to the
    centre (the in-plane distance is 1-Lipschitz) instead of the cell's half-diagonal.

    A point's polylines are scanned in blocks (curve k's blocks block_start[k]:block_end[k],
    block b's first segment block_seg[b], its span and height ranges): a block whose box cannot
    beat the best so far is passed over whole, and the scan stops at the first block that the
    gap along the span alone rules out."""
    G = starts.shape[0]
    C = origin.shape[0]
    n_max = 0
    for g in range(G):
        n_max = max(n_max, ends[g] - starts[g])
    S = np.empty(n_max)
    W2 = np.empty(n_max)
    LB = np.empty(n_max)
    inv_cell = 1.0 / g_cell
    half = 0.5 * g_cell * math.sqrt(2.0)
    for g in range(G):
        for c in range(C):
            ux, uy = u[c, 0], u[c, 1]
            k0, k1 = curve_start[c], curve_end[c]
            band_d, band_row, band_s = np.inf, -1, 0.0
            lb_min, seed_row = np.inf, -1
            # the conductor's figures as locals: the loop writes S, W2 and LB, which the
            # compiler cannot tell from these arrays, and would read them again every point
            banded = has_band[c]
            bx, by, bux, buy = b_p1[c, 0], b_p1[c, 1], b_u[c, 0], b_u[c, 1]
            bz1, bzlo, bzhi, bspan = b_p1[c, 2], b_zlo[c], b_zhi[c], b_span[c]
            ox, oy, wo = origin[c, 0], origin[c, 1], woff[c]
            gs0, gz0, gns, gnz, goff = g_s0[c], g_z0[c], g_ns[c], g_nz[c], g_off[c]
            a0 = starts[g]
            for i in range(a0, ends[g]):
                px, py, pz = q[i, 0], q[i, 1], q[i, 2]
                if banded:
                    rx, ry = px - bx, py - by
                    ob = abs(rx * -buy + ry * bux)
                    if ob < band_d and pz >= bzlo and pz <= bzhi:
                        sb = rx * bux + ry * buy
                        if sb >= 0.0 and sb <= bspan:
                            if (pz >= _catenary_z(bz1, b_C[c, 0], b_s0[c, 0], sb)
                                    and pz <= _catenary_z(bz1, b_C[c, 1], b_s0[c, 1], sb)):
                                band_d, band_row, band_s = ob, i, sb
                rx, ry = px - ox, py - oy
                s = rx * ux + ry * uy
                wl = max(abs(rx * -uy + ry * ux) - wo, 0.0)
                fi = (s - gs0) * inv_cell
                fj = (pz - gz0) * inv_cell
                if fi >= 0.0 and fj >= 0.0 and fi < gns and fj < gnz:
                    gd = np.float64(grid[goff + int(fi) * gnz + int(fj)])
                    lb = gd * gd
                else:
                    lb = np.inf
                    for k in range(k0, k1):
                        sg = max(smin[k] - s, s - smax[k], 0.0)
                        zg = max(zmin[k] - pz, pz - zmax[k], 0.0)
                        lb = min(lb, sg * sg + zg * zg)
                j = i - a0
                w2 = wl * wl
                S[j] = s
                W2[j] = w2
                lbj = lb + w2
                LB[j] = lbj
                if lbj < lb_min:
                    lb_min, seed_row = lbj, i
            cut0 = np.inf
            if band_d < np.inf:
                bb = band_d * (1.0 + _REL)
                cut0 = bb * bb
            if seed_row >= 0:
                j = seed_row - a0
                seed = _point_nearest(q[seed_row, 0], q[seed_row, 1], q[seed_row, 2], S[j], W2[j], np.inf,
                                      k0, k1, smin, smax, zmin, zmax, vend, vs, seg_a, seg_ab, seg_ab2,
                                      seg_zlo, seg_zhi, block_start, block_end, block_seg, block_slo,
                                      block_shi, block_zlo, block_zhi)[0]
                cut0 = min(cut0, seed)
            best2 = np.inf
            brow, bseg, bt = -1, -1, 0.0
            for i in range(a0, ends[g]):
                j = i - a0
                cut = min(best2, cut0) * (1.0 + _REL) + _ABS
                if LB[j] > cut:
                    continue
                # a tighter bound before the exact search: from the cell centre's distance less
                # the point's own distance to the centre, not the cell's half-diagonal (a cell
                # whose bound was clamped at 0 says nothing of its centre)
                pz = q[i, 2]
                fi = (S[j] - gs0) * inv_cell
                fj = (pz - gz0) * inv_cell
                if fi >= 0.0 and fj >= 0.0 and fi < gns and fj < gnz:
                    ci, cj = int(fi), int(fj)
                    gd = np.float64(grid[goff + ci * gnz + cj])
                    if gd > 0.0:
                        off = math.hypot(S[j] - (gs0 + (ci + 0.5) * g_cell), pz - (gz0 + (cj + 0.5) * g_cell))
                        li = max(gd + half - off - 1e-9 * (1.0 + gd), 0.0)
                        if li * li + W2[j] > cut:
                            continue
                pbest2, pcurve, pseg, pt = _point_nearest(q[i, 0], q[i, 1], q[i, 2], S[j], W2[j], cut,
                                                          k0, k1, smin, smax, zmin, zmax, vend, vs, seg_a,
                                                          seg_ab, seg_ab2, seg_zlo, seg_zhi, block_start,
                                                          block_end, block_seg, block_slo, block_shi,
                                                          block_zlo, block_zhi)
                if pcurve >= 0 and pbest2 < best2:
                    best2, brow, bseg, bt = pbest2, i, pseg, pt
            d = math.sqrt(best2) if brow >= 0 else np.inf
            if band_row >= 0 and band_d < d:
                out_row[g, c] = band_row - a0
                out_d[g, c] = band_d
                out_p[g, c, 0] = b_p1[c, 0] + band_s * b_u[c, 0]
                out_p[g, c, 1] = b_p1[c, 1] + band_s * b_u[c, 1]
                out_p[g, c, 2] = q[band_row, 2]
            elif brow >= 0:
                out_row[g, c] = brow - a0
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
