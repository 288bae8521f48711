"""Compiled inner loops of the maximum-likelihood fixes (``multilateration``).

The maths are ``multilateration``'s; here they run one report (or one report-road row)
at a time in machine code (numba, compiled on first use and cached beside this module),
so a batch costs its readings and not a NumPy call per operation: the vectorized form
paid about 1.5 ms per batch in fixed costs, whatever its size.

Every kernel reads a batch compacted to its heard readings (``_Heard``): arrays ``(M, N)``,
heard-reading slot first, weight ``w`` 1 where heard and 0 where padded. A report's loop
stops on its own once it has converged.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

from shared.arrays import FloatArray, IntArray
from shared.roads import RoadNetwork

__all__ = [
    "Network",
    "compact",
    "from_flat",
    "jit",
    "lm_fix",
    "network_arrays",
    "road_fix",
    "wapm_start",
]

LN10 = math.log(10.0)
LAM_MAX = 1e12

# compiled code is cached beside this module; where that folder is read-only (an
# installed image), under NUMBA_CACHE_DIR or the user's cache
jit = njit(cache=True, nogil=True, error_model="numpy")

# a road network's arrays: lengths, first segment and segment count of each road, and each
# segment's start and end point, start along its road, length and unit tangent
Network = tuple[
    FloatArray, IntArray, IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray
]
Work = tuple[
    FloatArray, npt.NDArray[np.float32], FloatArray, FloatArray, IntArray, IntArray, FloatArray
]


@jit
def _normal2(
    ax: FloatArray,
    ay: FloatArray,
    r0: FloatArray,
    w: FloatArray,
    j: int,
    x: float,
    y: float,
    k1: float,
    h2: float,
    out: FloatArray,
) -> None:
    """Report ``j`` at ``(x, y)``: ``C``, ``J'J`` (11, 12, 22), ``J'e`` (1, 2) and the
    Newton Hessian/2 (11, 12, 22) into ``out[0:9]``."""
    cost = a11 = a12 = a22 = g1 = g2 = sc = t11 = t12 = t22 = 0.0
    for i in range(ax.shape[0]):
        wi = w[i, j]
        if wi == 0.0:
            continue
        dx = x - ax[i, j]
        dy = y - ay[i, j]
        q = dx * dx + dy * dy + h2
        e = (k1 * math.log(q) + r0[i, j]) * wi
        c = -2.0 * k1 * wi / q
        jx = dx * c
        jy = dy * c
        cost += e * e
        a11 += jx * jx
        a12 += jx * jy
        a22 += jy * jy
        g1 += jx * e
        g2 += jy * e
        sc += e * c
        t11 += e * jx * jx
        t12 += e * jx * jy
        t22 += e * jy * jy
    out[0] = cost
    out[1] = a11
    out[2] = a12
    out[3] = a22
    out[4] = g1
    out[5] = g2
    out[6] = a11 - sc - t11 / k1
    out[7] = a12 - t12 / k1
    out[8] = a22 - sc - t22 / k1


@jit
def lm_fix(
    ax: FloatArray,
    ay: FloatArray,
    r0: FloatArray,
    w: FloatArray,
    x0: FloatArray,
    y0: FloatArray,
    gamma: float,
    h2: float,
    iters: int,
    tol_m: float,
    n_used: IntArray,
    min_sensors: int,
    sigma2: float,
    inflate: bool,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Levenberg-Marquardt of every report from ``(x0, y0)``: positions ``(N, 2)``, their
    covariances ``sigma2 (J'J)^-1`` ``(N, 2, 2)`` (times the reduced chi-square when above 1
    and ``inflate``), and whether each is well posed (at least ``min_sensors`` heard, ``J'J``
    regular, finite)."""
    n = x0.shape[0]
    k1 = 5.0 * gamma / LN10
    xy = np.empty((n, 2))
    cov = np.empty((n, 2, 2))
    well = np.zeros(n, dtype=np.bool_)
    cur = np.empty(9)
    trial = np.empty(9)
    tol2 = tol_m * tol_m
    for j in range(n):
        x = x0[j]
        y = y0[j]
        _normal2(ax, ay, r0, w, j, x, y, k1, h2, cur)
        lam = 1e-3
        for _ in range(iters):
            n11, n12, n22 = cur[6], cur[7], cur[8]
            if n11 > 0.0 and n11 * n22 - n12 * n12 > 0.0:
                b11, b12, b22 = n11, n12, n22
            else:
                b11, b12, b22 = cur[1], cur[2], cur[3]
            eps = 1e-9 * (b11 + b22) + 1e-300
            b11 = b11 * (1.0 + lam) + eps
            b22 = b22 * (1.0 + lam) + eps
            det = b11 * b22 - b12 * b12
            sx = (b22 * cur[4] - b12 * cur[5]) / det
            sy = (b11 * cur[5] - b12 * cur[4]) / det
            xt = x + sx
            yt = y + sy
            _normal2(ax, ay, r0, w, j, xt, yt, k1, h2, trial)
            if trial[0] < cur[0]:
                x = xt
                y = yt
                cur[:] = trial
                lam = lam / 3.0
            else:
                lam = min(lam * 10.0, LAM_MAX)
            if not (sx * sx + sy * sy > tol2 and lam < LAM_MAX):
                break
        xy[j, 0] = x
        xy[j, 1] = y
        a11, a12, a22 = cur[1], cur[2], cur[3]
        det = a11 * a22 - a12 * a12
        well[j] = (
            n_used[j] >= max(min_sensors, 1)
            and math.isfinite(det)
            and det > 1e-12 * (a11 + a22) ** 2
            and math.isfinite(x)
            and math.isfinite(y)
        )
        scale = sigma2
        if inflate:
            scale *= max(1.0, cur[0] / (max(n_used[j] - 2, 1) * sigma2))
        d = det if well[j] else 1.0
        cov[j, 0, 0] = scale * a22 / d
        cov[j, 1, 1] = scale * a11 / d
        cov[j, 0, 1] = cov[j, 1, 0] = -scale * a12 / d
    return xy, cov, well


@jit
def wapm_start(ax: FloatArray, ay: FloatArray, r0: FloatArray, w: FloatArray, k: int) -> FloatArray:
    """``(N, 2)`` linear-power WAPM of each report's ``k`` readings strongest relative to
    their P0 (all heard if ``k <= 0``; equal readings: the earlier slot); 0 if none heard."""
    m, n = ax.shape
    out = np.zeros((n, 2))
    take = np.empty(m, dtype=np.intp)
    for j in range(n):
        h = 0
        for i in range(m):
            if w[i, j] == 0.0:
                continue
            if k <= 0 or h < k:
                take[h] = i
                h += 1
                t = h - 1
            elif r0[i, j] > r0[take[h - 1], j]:
                t = h - 1
                take[t] = i
            else:
                continue
            while t > 0 and r0[take[t], j] > r0[take[t - 1], j]:
                take[t], take[t - 1] = take[t - 1], take[t]
                t -= 1
        if h == 0:
            continue
        top = r0[take[0], j]
        total = sx = sy = 0.0
        for t in range(h):
            i = take[t]
            wt = math.exp((r0[i, j] - top) * (LN10 / 10.0))
            total += wt
            sx += wt * ax[i, j]
            sy += wt * ay[i, j]
        out[j, 0] = sx / total
        out[j, 1] = sy / total
    return out


@jit
def compact(
    idx: IntArray, rssi: FloatArray, anchors: FloatArray, p0: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, IntArray]:
    """Sparse readings ``(N, K)`` to the ``(K, N)`` anchor x, y, ``rssi - P0`` and weight
    (1 heard, 0 padded) of the kernels, and the heard count of each report."""
    n, m = idx.shape
    ax = np.zeros((m, n))
    ay = np.zeros((m, n))
    r0 = np.zeros((m, n))
    w = np.zeros((m, n))
    used = np.zeros(n, dtype=np.intp)
    for j in range(n):
        for i in range(m):
            c = idx[j, i]
            v = rssi[j, i]
            if c < 0 or not math.isfinite(v):
                continue
            ax[i, j] = anchors[c, 0]
            ay[i, j] = anchors[c, 1]
            r0[i, j] = v - p0[c]
            w[i, j] = 1.0
            used[j] += 1
    return ax, ay, r0, w, used


@jit
def from_flat(counts: IntArray, cols: IntArray, values: FloatArray) -> tuple[IntArray, FloatArray]:
    """Readings laid end to end (``counts[i]`` of report i) to ``(N, K)`` sensor index
    (-1 pad) and RSSI (NaN pad), by sensor within a report; an unknown sensor (-1) or a
    non-finite RSSI is dropped, and a sensor heard twice keeps its strongest."""
    n = counts.shape[0]
    start = np.zeros(n + 1, dtype=np.intp)
    for j in range(n):
        start[j + 1] = start[j] + counts[j]
    width = 1
    for j in range(n):
        width = max(width, counts[j])
    idx = np.full((n, width), -1, dtype=np.intp)
    val = np.full((n, width), np.nan)
    kept = 1
    for j in range(n):
        h = 0
        for r in range(start[j], start[j + 1]):
            c = cols[r]
            v = values[r]
            if c < 0 or not math.isfinite(v):
                continue
            t = h
            while t > 0 and idx[j, t - 1] > c:
                t -= 1
            if t > 0 and idx[j, t - 1] == c:
                val[j, t - 1] = max(val[j, t - 1], v)
                continue
            for u in range(h, t, -1):
                idx[j, u] = idx[j, u - 1]
                val[j, u] = val[j, u - 1]
            idx[j, t] = c
            val[j, t] = v
            h += 1
        kept = max(kept, h)
    return idx[:, :kept].copy(), val[:, :kept].copy()


@jit
def _point_on_road(
    seg_a: FloatArray,
    seg_b: FloatArray,
    seg_s0: FloatArray,
    seg_len: FloatArray,
    k: int,
    last: int,
    s: float,
) -> tuple[int, float, float]:
    """The segment at ``s`` (from ``k`` on: ``s`` never decreases along a grid) and the point."""
    while k < last and seg_s0[k + 1] <= s:
        k += 1
    u = (s - seg_s0[k]) / seg_len[k]
    u = min(max(u, 0.0), 1.0)
    px = seg_a[k, 0] + u * (seg_b[k, 0] - seg_a[k, 0])
    py = seg_a[k, 1] + u * (seg_b[k, 1] - seg_a[k, 1])
    return k, px, py


@jit
def _grid_row(
    ax: FloatArray,
    ay: FloatArray,
    r0: FloatArray,
    w: FloatArray,
    j: int,
    rd: int,
    s0: float,
    offsets: FloatArray,
    lengths: FloatArray,
    first_seg: IntArray,
    n_seg: IntArray,
    seg_a: FloatArray,
    seg_b: FloatArray,
    seg_s0: FloatArray,
    seg_len: FloatArray,
    k1: float,
    h2: float,
    buf: FloatArray,
    hbuf: npt.NDArray[np.float32],
) -> tuple[float, float, float, float]:
    """Report ``j`` on road ``rd``: the cost on the grid ``s0 + offsets`` (clipped to the
    road) and its two lowest local minima ``(s1, c1, s2, c2)`` (``s2 = s1`` and ``c2 =
    inf`` when alone). In float32 (it only places the basins), relative to the grid's
    centre; ``buf`` (3, G) and ``hbuf`` (4, max(G, M)) are work space."""
    g = offsets.shape[0]
    m = ax.shape[0]
    f32 = np.float32
    grid, gx, gy = buf[0], buf[1], buf[2]
    hx, hy, hk, cost = hbuf[0], hbuf[1], hbuf[2], hbuf[3]
    length = lengths[rd]
    k = first_seg[rd]
    last = k + n_seg[rd] - 1
    for t in range(g):
        s = min(max(s0 + offsets[t], 0.0), length)
        grid[t] = s
        k, gx[t], gy[t] = _point_on_road(seg_a, seg_b, seg_s0, seg_len, k, last, s)
    cx = gx[g // 2]
    cy = gy[g // 2]
    h = 0
    for i in range(m):
        if w[i, j] != 0.0:
            hx[h] = f32(ax[i, j] - cx)
            hy[h] = f32(ay[i, j] - cy)
            hk[h] = f32(r0[i, j] / k1)
            h += 1
    h2f = f32(h2)
    tiny = f32(1e-6)
    for t in range(g):
        px = f32(gx[t] - cx)
        py = f32(gy[t] - cy)
        c = f32(0.0)
        for i in range(h):
            dx = px - hx[i]
            dy = py - hy[i]
            e = math.log(max(dx * dx + dy * dy + h2f, tiny)) + hk[i]
            c += e * e
        cost[t] = c
    b1 = b2 = -1
    v1 = v2 = np.inf
    for t in range(g):
        ct = float(cost[t])
        if t > 0 and ct > cost[t - 1]:
            continue
        if t < g - 1 and ct > cost[t + 1]:
            continue
        if ct < v1:
            b2, v2 = b1, v1
            b1, v1 = t, ct
        elif ct < v2:
            b2, v2 = t, ct
    k2 = k1 * k1
    if b2 < 0:
        return grid[b1], v1 * k2, grid[b1], np.inf
    return grid[b1], v1 * k2, grid[b2], v2 * k2


@jit
def _eval1(
    cc: FloatArray,
    bb: FloatArray,
    r0: FloatArray,
    w: FloatArray,
    j: int,
    s: float,
    k1: float,
    out: FloatArray,
) -> None:
    """Cost, gradient of the model, Gauss-Newton and Newton curvatures (halved) at ``s``."""
    k2 = 2.0 * k1
    cost = ge = gg = ed = 0.0
    for i in range(cc.shape[0]):
        wi = w[i, j]
        if wi == 0.0:
            continue
        d = s - cc[i]
        dd = d * d
        q = dd + bb[i]
        e = (k1 * math.log(q) + r0[i, j]) * wi
        u = wi / q
        g = k2 * d * u
        cost += e * e
        ge -= g * e
        gg += g * g
        ed += e * k2 * (bb[i] - dd) * u * u
    out[0] = cost
    out[1] = ge
    out[2] = gg
    out[3] = gg + ed


@jit
def _refine_row(
    ax: FloatArray,
    ay: FloatArray,
    r0: FloatArray,
    w: FloatArray,
    j: int,
    k: int,
    s: float,
    lo: float,
    hi: float,
    seg_a: FloatArray,
    seg_tangent: FloatArray,
    seg_s0: FloatArray,
    k1: float,
    h2: float,
    iters: int,
    buf: FloatArray,
) -> tuple[float, float, float]:
    """1-D Levenberg-Marquardt of report ``j`` on segment ``k`` over ``s`` in ``[lo, hi]``:
    the solution, its cost and its Gauss-Newton curvature (halved). On the segment's line
    ``q_i = (s - c_i)^2 + b_i`` (``c_i`` the along-road coordinate of anchor ``i``'s foot,
    ``b_i`` its squared distance to the line plus ``h^2``). ``buf`` (4, M) is work space."""
    cc, bb, cur, trial = buf[0], buf[1], buf[2, :4], buf[3, :4]
    tx = seg_tangent[k, 0]
    ty = seg_tangent[k, 1]
    for i in range(ax.shape[0]):
        rx = ax[i, j] - seg_a[k, 0]
        ry = ay[i, j] - seg_a[k, 1]
        c = rx * tx + ry * ty
        b = rx * rx + ry * ry - c * c
        bb[i] = max(b, 0.0) + h2
        cc[i] = c + seg_s0[k]
    s = min(max(s, lo), hi)
    _eval1(cc, bb, r0, w, j, s, k1, cur)
    lam = 1e-3
    for _ in range(iters):
        curv = cur[3] if cur[3] > 0.0 else cur[2]
        step = cur[1] / (curv * (1.0 + lam) + 1e-300)
        st = min(max(s + step, lo), hi)
        _eval1(cc, bb, r0, w, j, st, k1, trial)
        better = trial[0] < cur[0]
        moved = abs(st - s) if better else 0.0
        if better:
            s = st
            cur[:] = trial
            lam = lam / 3.0
        else:
            lam = min(lam * 10.0, LAM_MAX)
        if moved < 1e-9 and (lam >= LAM_MAX or abs(step) < 1e-9 or better):
            break
    return s, cur[0], cur[2]


@jit
def _segment_at(seg_s0: FloatArray, first: int, last: int, s: float) -> int:
    """The segment of a road (``first`` to ``last``) at ``s``: a vertex starts its segment."""
    k = first
    while k < last and seg_s0[k + 1] <= s:
        k += 1
    return k


@jit
def _fix_one(
    ax: FloatArray,
    ay: FloatArray,
    r0: FloatArray,
    w: FloatArray,
    j: int,
    roads: IntArray,
    s0s: FloatArray,
    count: int,
    offsets: FloatArray,
    step_m: float,
    refine: int,
    refine_margin: float,
    net: Network,
    k1: float,
    h2: float,
    iters: int,
    work: Work,
) -> tuple[int, float, float, float]:
    """Road-constrained maximum likelihood of report ``j`` on its ``count`` candidate
    roads (``roads``, starts ``s0s``): the grid's two lowest basins of each road; the
    ``refine`` lowest of them within ``refine_margin`` of the lowest (the lowest always),
    each refined on ``+- step_m`` split at the road's vertices; the lowest cost wins (ties:
    the lower road index). Returns the road (-1 if none), along-road coordinate, cost and
    Gauss-Newton curvature (halved)."""
    lengths, first_seg, n_seg, seg_a, seg_b, seg_s0, seg_len, seg_tangent = net
    gbuf, hbuf, rbuf, b_cost, b_key, b_road, b_s = work
    nb = 0
    for r in range(count):
        rd = roads[r]
        s1, c1, s2, c2 = _grid_row(
            ax, ay, r0, w, j, rd, s0s[r], offsets, lengths, first_seg, n_seg, seg_a, seg_b,
            seg_s0, seg_len, k1, h2, gbuf, hbuf,
        )  # fmt: skip
        # ties break as if the first minima of every road came before the second ones
        for key, s_b, c_b in ((r, s1, c1), (count + r, s2, c2)):
            t = nb
            while t > 0 and (b_cost[t - 1] > c_b or (b_cost[t - 1] == c_b and b_key[t - 1] > key)):
                b_cost[t] = b_cost[t - 1]
                b_key[t] = b_key[t - 1]
                b_road[t] = b_road[t - 1]
                b_s[t] = b_s[t - 1]
                t -= 1
            b_cost[t] = c_b
            b_key[t] = key
            b_road[t] = rd
            b_s[t] = s_b
            nb += 1
    best_road = -1
    best_s = 0.0
    best_cost = np.inf
    best_info = 0.0
    if nb == 0:
        return best_road, best_s, best_cost, best_info
    lowest = b_cost[0]
    for t in range(min(max(refine, 1), nb)):
        if t > 0 and not (math.isfinite(b_cost[t]) and b_cost[t] <= lowest + refine_margin):
            continue
        rd = b_road[t]
        first = first_seg[rd]
        last = first + n_seg[rd] - 1
        length = lengths[rd]
        lo = max(b_s[t] - step_m, 0.0)
        hi = min(b_s[t] + step_m, length)
        k_lo = _segment_at(seg_s0, first, last, min(max(lo, 0.0), length))
        k_hi = max(k_lo, _segment_at(seg_s0, first, last, min(max(hi, 0.0), length)))
        if k_hi > first and seg_s0[k_hi] >= hi and k_hi > k_lo:
            k_hi -= 1
        for k in range(k_lo, k_hi + 1):
            kk = min(k, last)
            sv, c, info = _refine_row(
                ax, ay, r0, w, j, kk, b_s[t], max(lo, seg_s0[kk]),
                min(hi, seg_s0[kk] + seg_len[kk]), seg_a, seg_tangent, seg_s0, k1, h2, iters,
                rbuf,
            )  # fmt: skip
            if c < best_cost or (c == best_cost and rd < best_road):
                best_cost = c
                best_road = rd
                best_s = sv
                best_info = info
    return best_road, best_s, best_cost, best_info


@jit
def _work(m: int, g: int, rows: int) -> Work:
    """Work space of ``_fix_one`` for ``m`` readings, ``g`` grid points and ``rows`` roads."""
    return (
        np.empty((3, g)),
        np.empty((4, max(g, m)), dtype=np.float32),
        np.empty((4, max(m, 4))),
        np.empty(2 * rows),
        np.empty(2 * rows, dtype=np.intp),
        np.empty(2 * rows, dtype=np.intp),
        np.empty(2 * rows),
    )


@jit
def _point_at(net: Network, rd: int, s: float, out_xy: FloatArray, out_t: FloatArray) -> None:
    """The point and unit tangent at ``s`` (clipped) on road ``rd`` into ``out_xy``, ``out_t``."""
    lengths, first_seg, n_seg, seg_a, seg_b, seg_s0, seg_len, seg_tangent = net
    first = first_seg[rd]
    s = min(max(s, 0.0), lengths[rd])
    k = _segment_at(seg_s0, first, first + n_seg[rd] - 1, s)
    u = min(max((s - seg_s0[k]) / seg_len[k], 0.0), 1.0)
    out_xy[0] = seg_a[k, 0] + u * (seg_b[k, 0] - seg_a[k, 0])
    out_xy[1] = seg_a[k, 1] + u * (seg_b[k, 1] - seg_a[k, 1])
    out_t[0] = seg_tangent[k, 0]
    out_t[1] = seg_tangent[k, 1]


@jit
def road_fix(
    ax: FloatArray,
    ay: FloatArray,
    r0: FloatArray,
    w: FloatArray,
    row_start: IntArray,
    road: IntArray,
    s0: FloatArray,
    offsets: FloatArray,
    step_m: float,
    refine: int,
    refine_margin: float,
    net: Network,
    gamma: float,
    h2: float,
    iters: int,
) -> tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """``_fix_one`` of every report, its candidates rows ``row_start[j]`` to
    ``row_start[j + 1]`` of ``road`` and ``s0``: the road, along-road coordinate, cost,
    Gauss-Newton curvature, point ``(N, 2)`` and tangent ``(N, 2)``."""
    n = row_start.shape[0] - 1
    k1 = 5.0 * gamma / LN10
    out_road = np.full(n, -1, dtype=np.intp)
    out_s = np.zeros(n)
    out_cost = np.full(n, np.inf)
    out_info = np.zeros(n)
    out_xy = np.zeros((n, 2))
    out_t = np.zeros((n, 2))
    widest = 1
    for j in range(n):
        widest = max(widest, row_start[j + 1] - row_start[j])
    work = _work(ax.shape[0], offsets.shape[0], widest)
    for j in range(n):
        lo = row_start[j]
        rd, sv, c, info = _fix_one(
            ax, ay, r0, w, j, road[lo:], s0[lo:], row_start[j + 1] - lo, offsets, step_m,
            refine, refine_margin, net, k1, h2, iters, work,
        )  # fmt: skip
        out_road[j], out_s[j], out_cost[j], out_info[j] = rd, sv, c, info
        if rd >= 0:
            _point_at(net, rd, sv, out_xy[j], out_t[j])
    return out_road, out_s, out_cost, out_info, out_xy, out_t


def network_arrays(network: RoadNetwork) -> Network:
    """The arrays of ``network`` the kernels take (``Network``), read-only whatever the
    network's own flags (a network unpickled in a refit worker has writable arrays)."""
    n = network
    ro = read_only
    return (
        ro(n.lengths_m), ro(n.road_first_seg), ro(n.road_n_seg), ro(n.seg_a), ro(n.seg_b),
        ro(n.seg_s0), ro(n.seg_len), ro(n.seg_tangent),
    )  # fmt: skip


def read_only(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """A C-contiguous read-only view of ``a`` (a copy only if it is not contiguous): a
    kernel compiles once for its arguments' types, and writable and read-only arrays are
    types of their own, so the callers of a kernel pass one kind."""
    out = np.ascontiguousarray(a).view()
    out.flags.writeable = False
    return out
