"""Compiled CPU kernels of the plane sweep (numba).

:func:`sweep_source` does, for one source and a block of (hypothesis, row) work, what the torch
path does per chunk of hypotheses with whole tensors (project, ``grid_sample``, box-filter NCC,
mask, best-k): per hypothesis it walks down the rows, warps each row of the source once into a
ring of the ``2r+1`` rows that the current windows span, keeps the windows' column sums of
``s``, ``s^2`` and ``s * ref`` (float64, added as a row enters and subtracted as it leaves), and
per output row takes the window sums from prefix sums of those along x; so every (pixel,
hypothesis) costs one bilinear sample and a few adds, and nothing per hypothesis is as large as
the image. :func:`filter_scores` and :func:`pick_winners` then do the torch path's mean of the
best-k, box or max filter, winner-take-all and choice of plane family. :func:`grey_rows`,
:func:`plane_family` and :func:`band_planes` do the work between the sweeps (grey images, the
first stage's planes, the finer stages' bands) on the same threads, with the tensor path's values
exactly: as single-threaded torch operations they took 40 % of a 6 MP estimate.

The loops are written so that LLVM vectorises those without gathers: plain loop indices (an
offset index gets numba's negative-index wraparound, a select per read),
``error_model="numpy"`` (Python's check for a division by zero is a branch per division), and
in the winners' kernels no ``a[x] = max(a[x], b[x])``: a maximum stored back where it was read
becomes a store of ``b`` only where it is larger, a masked store, microcoded on AMD (4x slower
there); those updates write into another row (two rows taking turns). The sweep's best-k merge
keeps its in-place maximum: written out of place it measured no faster.

The kernels release the GIL (``nogil``) instead of using numba's parallel loops:
:func:`run_tasks` hands blocks to a few Python threads that each take the next block when done.
On a machine shared with other processes a thread that the system pauses then delays only its
own blocks (OpenMP's static split would make every other thread wait for it at the end of each
loop), and an idle thread sleeps in a lock instead of spinning; no process-wide threading state
(numba's threading layer, OpenMP settings) is touched.
"""
from __future__ import annotations

import itertools
import math
import threading

import numpy as np
from numba import njit

# IEEE semantics but for the order of operations (as the fusion kernels; no 'nnan'/'ninf').
_FAST = {"nsz", "arcp", "contract", "reassoc"}


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def _warp_row(flat, Hs, Ws, M, bv, hrow, yy, lo, hi, check_range, rrow, s_out, sr_out, ok_out, idx, fxs, fys, xs):
    """Reference row ``yy`` warped through its inverse depths ``hrow`` (W,) from the source
    ``flat`` (Hs*Ws,): bilinear samples into ``s_out`` (border repeated, as ``grid_sample``
    with ``padding_mode="border"``), the samples times the reference row ``rrow`` into
    ``sr_out``, and into ``ok_out`` whether the sample is valid (in front of the source, inside
    it, and with ``check_range`` its inverse depth inside ``[lo, hi]``). The projection runs in
    float32, as the torch path's sampling grid does (8 lanes instead of 4). idx (W,) uint32, fxs,
    fys (W,) float32 are scratch; xs (W,) float32 holds 0..W-1 (converting the loop index to
    float is a scalar instruction per lane, loading it is not). The sample indices are unsigned
    (no negative-index wraparound per read); a source has fewer than 2^31 pixels."""
    f32 = np.float32
    xmax, ymax = f32(Ws - 1.0), f32(Hs - 1.0)
    c0 = f32(M[0, 1] * yy + M[0, 2])
    c1 = f32(M[1, 1] * yy + M[1, 2])
    c2 = f32(M[2, 1] * yy + M[2, 2])
    m00, m10, m20 = f32(M[0, 0]), f32(M[1, 0]), f32(M[2, 0])
    b0, b1, b2 = f32(bv[0]), f32(bv[1]), f32(bv[2])
    eps, zero = f32(1e-6), f32(0.0)
    W = hrow.shape[0]
    xm, ym = np.int32(Ws - 2), np.int32(Hs - 2)
    ws, wsu = np.int32(Ws), np.uint32(Ws)
    for x in range(W):  # projection, the sample's top-left corner and its weights (vectorises)
        q = hrow[x]
        xf = xs[x]
        w = m20 * xf + c2 + b2 * q
        iw = f32(1.0) / max(w, eps)
        px = (m00 * xf + c0 + b0 * q) * iw
        py = (m10 * xf + c1 + b1 * q) * iw
        good = (w > eps) & (px >= zero) & (px <= xmax) & (py >= zero) & (py <= ymax)
        if check_range:
            good = good & (hrow[x] >= lo) & (hrow[x] <= hi)
        ok_out[x] = np.uint8(good)
        px = min(max(px, zero), xmax)
        py = min(max(py, zero), ymax)
        x0 = min(np.int32(px), xm)
        y0 = min(np.int32(py), ym)
        fxs[x] = px - f32(x0)
        fys[x] = py - f32(y0)
        idx[x] = np.uint32(y0 * ws + x0)
    one = np.uint32(1)
    for x in range(W):  # the samples (gathers: scalar)
        i = idx[x]
        j = i + wsu
        fx, fy = fxs[x], fys[x]
        top = flat[i] + fx * (flat[i + one] - flat[i])
        bot = flat[j] + fx * (flat[j + one] - flat[j])
        v = top + fy * (bot - top)
        s_out[x] = v
        sr_out[x] = v * rrow[x]


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def sweep_source(src, M, bv, hyp, d0, d1, y0, y1, ref, ref_mean, ref_inv_std, radius, min_std, lo, hi,
                 check_range, no_evidence, best, seen):
    """Merge one source's windowed NCC into the running best-k, for hypotheses d0..d1-1 and
    reference rows y0..y1-1.

    src (Hs,Ws) float32 grey source; M (3,3), bv (3,) float64: the source pixel of reference
    pixel u = (x, y, 1) at inverse depth q is ``(M u + q bv)`` dehomogenised (``K_s R K_r^-1``,
    ``K_s t``); hyp (D,H,W) float32 inverse depths; ref, ref_mean, ref_inv_std (H,W) the
    reference's centred grey image and window statistics (:func:`.ncc.reference_windows`).
    NCC as :func:`.ncc.ncc` over ``(2 radius + 1)^2`` windows cut to the image, ``no_evidence``
    where the sample is invalid (see :func:`_warp_row`; ``lo``, ``hi`` float32). best (k,D,H,W)
    float32 sorted largest first, updated in place; seen (D,H,W) uint8 += valid.
    """
    H, W = ref.shape
    Hs, Ws = src.shape
    flat = src.ravel()
    k = best.shape[0]
    r = radius
    R = 2 * r + 1
    ring_s = np.empty((R, W), np.float32)  # the warped rows the windows span (row yy in slot yy % R)...
    ring_sr = np.empty((R, W), np.float32)  # ... times the reference
    ring_ok = np.empty((R, W), np.uint8)
    c_s = np.empty(W)  # column sums over the window's rows of s, s^2, s * ref
    c_ss = np.empty(W)
    c_sr = np.empty(W)
    p_s = np.empty(W + 1)  # their prefix sums along the row
    p_ss = np.empty(W + 1)
    p_sr = np.empty(W + 1)
    sim = np.empty(W, np.float32)  # a row's NCC
    idx = np.empty(W, np.uint32)
    xs = np.arange(W).astype(np.float32)
    fxs = np.empty(W, np.float32)
    fys = np.empty(W, np.float32)
    inv_nx = np.empty(W)  # 1 / window width
    for x in range(W):
        inv_nx[x] = 1.0 / (min(x + r, W - 1) - max(x - r, 0) + 1)
    var_min = min_std * min_std
    for d in range(d0, d1):
        c_s[:] = 0.0
        c_ss[:] = 0.0
        c_sr[:] = 0.0
        for y in range(y0, y1):
            first = y == y0
            for yy in range(max(0, y - r) if first else y + r, min(H, y + r + 1)):  # rows entering
                s = yy % R
                if not first and yy - R >= 0:  # the row leaving the window has the same slot
                    _sub_row(ring_s[s], ring_sr[s], c_s, c_ss, c_sr)
                _warp_row(flat, Hs, Ws, M, bv, hyp[d, yy], yy, lo, hi, check_range, ref[yy], ring_s[s],
                          ring_sr[s], ring_ok[s], idx, fxs, fys, xs)
                for x in range(W):
                    v = ring_s[s, x]
                    c_s[x] += v
                    c_ss[x] += v * v
                    c_sr[x] += ring_sr[s, x]
            if not first and y + r >= H and y - r - 1 >= 0:  # near the bottom the window only shrinks
                s = (y - r - 1) % R
                _sub_row(ring_s[s], ring_sr[s], c_s, c_ss, c_sr)
            inv_ny = 1.0 / (min(y + r, H - 1) - max(y - r, 0) + 1)
            a, b, c = 0.0, 0.0, 0.0
            p_s[0], p_ss[0], p_sr[0] = 0.0, 0.0, 0.0
            for x in range(W):  # prefix sums along the row (serial)
                a += c_s[x]
                b += c_ss[x]
                c += c_sr[x]
                p_s[x + 1], p_ss[x + 1], p_sr[x + 1] = a, b, c
            _ncc_row(p_s, p_ss, p_sr, r, inv_ny, inv_nx, ref_mean[y], ref_inv_std[y], ring_ok[y % R], var_min,
                     no_evidence, sim)
            okr = ring_ok[y % R]
            srow = seen[d, y]
            for x in range(W):
                srow[x] += okr[x]
            for i in range(k):  # insert into the sorted best-k: 2k-1 max/min per pixel, no branches
                brow = best[i, d, y]
                for x in range(W):
                    bb = brow[x]
                    v = sim[x]
                    brow[x] = max(bb, v)
                    sim[x] = min(bb, v)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def _ncc_row(p_s, p_ss, p_sr, r, inv_ny, inv_nx, mrow, irow, okr, var_min, no_evidence, sim):
    """sim (W,) float32: a row's NCC (as :func:`.ncc.ncc`) from the prefix sums p_s, p_ss, p_sr
    (W+1,) along the row of the windows' column sums of s, s^2, s * ref: windows [x - r, x + r]
    cut to the row, means times inv_ny * inv_nx[x]; ``no_evidence`` where okr (W,) is 0. The
    interior in one pass over plain indices (window sums, means and NCC together: separate passes
    per sum were 6-9 % slower), the r pixels at either end apart."""
    W = sim.shape[0]
    n = W - 2 * r
    ne = np.float32(no_evidence)
    if n > 0:
        R = 2 * r + 1
        hs, ls, hss, lss, hsr, lsr = p_s[R:], p_s[:n], p_ss[R:], p_ss[:n], p_sr[R:], p_sr[:n]
        f, mr, ir, ok, out = inv_nx[r:], mrow[r:], irow[r:], okr[r:], sim[r:]
        for x in range(n):
            g = inv_ny * f[x]
            out[x] = _ncc_px((hs[x] - ls[x]) * g, (hss[x] - lss[x]) * g, (hsr[x] - lsr[x]) * g, mr[x], ir[x], ok[x],
                             var_min, ne)
    for x in range(min(r, W)):  # the ends: windows cut to the row
        _ncc_end(p_s, p_ss, p_sr, r, inv_ny, inv_nx, mrow, irow, okr, var_min, ne, sim, x)
    for x in range(max(W - r, r), W):
        _ncc_end(p_s, p_ss, p_sr, r, inv_ny, inv_nx, mrow, irow, okr, var_min, ne, sim, x)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST, inline="always")
def _ncc_end(p_s, p_ss, p_sr, r, inv_ny, inv_nx, mrow, irow, okr, var_min, no_evidence, sim, x):
    """sim[x] of :func:`_ncc_row` at a pixel within r of the row's ends."""
    W = sim.shape[0]
    lo, hi = max(x - r, 0), min(x + r, W - 1) + 1
    g = inv_ny * inv_nx[x]
    sim[x] = _ncc_px((p_s[hi] - p_s[lo]) * g, (p_ss[hi] - p_ss[lo]) * g, (p_sr[hi] - p_sr[lo]) * g, mrow[x], irow[x],
                     okr[x], var_min, no_evidence)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST, inline="always")
def _ncc_px(mean_s, mean_ss, mean_sr, mean_r, inv_std_r, ok, var_min, no_evidence):
    """One window's NCC from its means of s, s^2, s * ref and the reference's mean and 1/std."""
    var_s = mean_ss - mean_s * mean_s
    cov = mean_sr - mean_s * mean_r
    v = min(max(cov / math.sqrt(max(var_s, var_min)) * inv_std_r, -1.0), 1.0)
    v = v if var_s >= var_min else 0.0  # a flat warped window carries no evidence
    return np.float32(v) if ok else no_evidence


@njit(cache=True, nogil=True, error_model="numpy", inline="always", fastmath=_FAST)
def _sub_row(s_row, sr_row, c_s, c_ss, c_sr):
    """Remove one warped row from the window's column sums."""
    for x in range(s_row.shape[0]):
        v = s_row[x]
        c_s[x] -= v
        c_ss[x] -= v * v
        c_sr[x] -= sr_row[x]


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def filter_scores(best, d0, d1, mode, radius, out):
    """The aggregated score of hypotheses d0..d1-1: the mean of the best-k (written over
    ``best[0]``), then with mode 1 its mean over each ``(2 radius + 1)^2`` window cut to the
    image (``box_mean``), with mode 2 its maximum there (``max_pool2d`` with -inf padding), with
    mode 0 unfiltered; into out (D,H,W) float32, which may be ``best[1]`` (read only through
    ``best[0]`` once the mean is taken). Means are summed in float64, maxima taken in float32
    (exact)."""
    k, _, H, W = best.shape
    r = radius if mode else 0
    R = 2 * r + 1
    ring = np.empty((R, W))  # mode 0 / 1: the rows of the window, filtered along x
    ring32 = np.empty((R, W), np.float32)  # mode 2: the same
    t1 = np.empty(W, np.float32)  # scratch rows of the running maximum (taking turns)
    t2 = np.empty(W, np.float32)
    acc = np.empty(W)
    inv_nx = np.empty(W)
    for x in range(W):
        inv_nx[x] = 1.0 / (min(x + r, W - 1) - max(x - r, 0) + 1)
    inv_k = 1.0 / k
    for d in range(d0, d1):
        if k > 1:
            for y in range(H):
                for x in range(W):
                    acc[x] = best[0, d, y, x]
                for i in range(1, k):
                    for x in range(W):
                        acc[x] += best[i, d, y, x]
                for x in range(W):
                    best[0, d, y, x] = np.float32(acc[x] * inv_k)
        src, dst = best[0, d], out[d]
        for y in range(-r, H):
            yy = y + r  # the row entering the window
            if yy < H:
                if mode == 2:
                    _row_max(src[yy], ring32[yy % R], t1, r)
                else:
                    _filter_row(src[yy], ring[yy % R], r, inv_nx)
            if y < 0:
                continue
            lo_y, hi_y = max(y - r, 0), min(y + r, H - 1)
            o = dst[y]
            if mode == 2:
                cur = ring32[lo_y % R]
                if hi_y == lo_y:
                    o[:] = cur
                for yy in range(lo_y + 1, hi_y + 1):
                    nxt = o if yy == hi_y else (t1 if (yy - lo_y) % 2 else t2)
                    _max_into(cur, ring32[yy % R], nxt)
                    cur = nxt
                continue
            acc[:] = ring[lo_y % R]
            for yy in range(lo_y + 1, hi_y + 1):
                slot = ring[yy % R]
                for x in range(W):
                    acc[x] += slot[x]
            inv_n = 1.0 / (hi_y - lo_y + 1)
            for x in range(W):
                o[x] = np.float32(acc[x] * inv_n)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def _filter_row(row, slot, r, inv_nx):
    """slot (W,) float64: the row's mean over [x - r, x + r] cut to the row; a pass per
    offset, each over plain indices (so that it vectorises)."""
    W = row.shape[0]
    for x in range(W):
        slot[x] = row[x]
    for j in range(1, r + 1):
        ahead, lo_part = row[j:], slot[:max(W - j, 0)]  # x takes x + j
        behind, hi_part = row[:max(W - j, 0)], slot[j:]  # x takes x - j
        for x in range(lo_part.shape[0]):
            lo_part[x] += ahead[x]
        for x in range(hi_part.shape[0]):
            hi_part[x] += behind[x]
    for x in range(W):
        slot[x] *= inv_nx[x]


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def _row_max(row, out, tmp, r):
    """out (W,) float32: the row's maximum over [x - r, x + r] cut to the row, as r passes of
    the maximum over [x - 1, x + 1] (they compose), written out of place, tmp (W,) scratch."""
    W = row.shape[0]
    if r == 0 or W == 1:
        out[:] = row
        return
    n = W - 2
    cur = row
    for j in range(r):
        nxt = out if (r - j) % 2 == 1 else tmp  # the last pass writes into out
        a, b, c, o = cur[:n], cur[1:n + 1], cur[2:], nxt[1:n + 1]
        for x in range(n):
            o[x] = max(max(a[x], b[x]), c[x])
        nxt[0] = max(cur[0], cur[1])
        nxt[W - 1] = max(cur[W - 2], cur[W - 1])
        cur = nxt


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST, inline="always")
def _max_into(a, b, out):
    """out = the elementwise maximum of a and b (all (W,); out is neither)."""
    for x in range(out.shape[0]):
        out[x] = max(a[x], b[x])


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST, inline="always")
def _exp_neg(x):
    """e^x in float32 for x <= 0 (clamped at -87, where e^x reaches float32's smallest normal),
    vectorisable (``math.exp`` is a scalar call, 6-10 ns): 2^(x log2 e) with the exponent split
    into an integer n and a remainder in [-1/2, 1/2], a degree-6 Taylor polynomial for 2^remainder
    and 2^-n as a product of seven powers picked by the bits of -n. Relative error <= 4e-6 (most
    of it the float32 rounding of x log2 e at large |x|)."""
    f32 = np.float32
    y = max(x, f32(-87.0)) * f32(1.4426950408889634)  # log2(e)
    n = np.floor(y + f32(0.5))
    t = (y - n) * f32(0.6931471805599453)  # ln 2
    p = f32(1.0) + t * (f32(1.0) + t * (f32(0.5) + t * (f32(1.0 / 6.0) + t * (f32(1.0 / 24.0) + t * (
        f32(1.0 / 120.0) + t * f32(1.0 / 720.0))))))
    m = np.int32(-n)  # 0..126
    s = f32(1.0)
    s *= f32(0.5) if m & 1 else f32(1.0)
    s *= f32(0.25) if m & 2 else f32(1.0)
    s *= f32(0.0625) if m & 4 else f32(1.0)
    s *= f32(0.00390625) if m & 8 else f32(1.0)
    s *= f32(1.52587890625e-05) if m & 16 else f32(1.0)
    s *= f32(2.3283064365386963e-10) if m & 32 else f32(1.0)
    s *= f32(5.421010862427522e-20) if m & 64 else f32(1.0)
    return p * s


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def pick_winners(score, seen, hyp, families, temperature, y0, y1, q_out, score_out, mass_out, nv_out, step_out):
    """Winner-take-all of rows y0..y1-1, as ``PlaneSweepEstimator._winner`` and ``_pick_family``:
    per family of ``D / families`` consecutive hypotheses of score (D,H,W) float32, the best
    hypothesis (the first of equals), refined by a parabola through its neighbours, with the
    soft-max mass (temperature; float32, :func:`_exp_neg`) within one step of it and the sources
    that see it (seen (D,H,W)); then per pixel the family whose winner scores best. hyp (D,H,W)
    float32 inverse depths with a uniform step per pixel. Writes q_out, score_out, mass_out,
    nv_out, step_out (H,W)."""
    D, H, W = score.shape
    Df = D // families
    f32 = np.float32
    tops = np.empty((2, W), np.float32)  # the running maximum and its index, two rows taking turns
    args = np.empty((2, W), np.int32)
    arg0 = np.zeros(W, np.int32)
    den = np.empty(W, np.float32)
    inv_t = f32(1.0 / temperature)
    for y in range(y0, y1):
        for f in range(families):
            base = f * Df
            top, arg = score[base, y], arg0
            for j in range(1, Df):
                row, jj = score[base + j, y], np.int32(j)
                t_new, a_new = tops[j % 2], args[j % 2]
                for x in range(W):
                    v, t = row[x], top[x]
                    better = v > t
                    t_new[x] = v if better else t
                    a_new[x] = jj if better else arg[x]
                top, arg = t_new, a_new
            den[:] = 0.0
            for j in range(Df):
                row = score[base + j, y]
                for x in range(W):
                    den[x] += _exp_neg((row[x] - top[x]) * inv_t)
            for x in range(W):
                i = arg[x]
                im, ip = base + max(i - 1, 0), base + min(i + 1, Df - 1)
                s0, sm, sp = top[x], score[im, y, x], score[ip, y, x]
                if f > 0 and not s0 > score_out[y, x]:
                    continue
                step = abs(np.float64(hyp[base + 1, y, x]) - hyp[base, y, x]) if Df > 1 else 0.0
                curv = np.float64(sm) - 2.0 * s0 + sp  # < 0 at a strict maximum
                offset = 0.0
                if i > 0 and i < Df - 1 and curv < -1e-6:
                    offset = min(max(0.5 * (np.float64(sm) - sp) / curv, -0.5), 0.5)
                mass = f32(1.0)
                if i > 0:
                    mass += _exp_neg((sm - s0) * inv_t)
                if i < Df - 1:
                    mass += _exp_neg((sp - s0) * inv_t)
                q_out[y, x] = np.float32(hyp[base + i, y, x] + offset * step)
                score_out[y, x] = s0
                mass_out[y, x] = min(max(mass / den[x], f32(0.0)), f32(1.0))
                nv_out[y, x] = seen[base + i, y, x]
                step_out[y, x] = np.float32(step)


# ---------------------------------------------------------------- the work between the sweeps
# (no fastmath: these round exactly as the torch path's tensor operations do)


@njit(cache=True, nogil=True)
def grey_rows(image, y0, y1, out):
    """Rows y0..y1-1 of an (H,W,C) uint8 RGB(A) image (C >= 3) into out (H,W) float32:
    ``(0.299 R + 0.587 G + 0.114 B) / 255 - 0.5`` (as ``planesweep._grey``)."""
    w0, w1, w2 = np.float32(0.299), np.float32(0.587), np.float32(0.114)
    scale, half = np.float32(1.0 / 255.0), np.float32(0.5)
    for y in range(y0, y1):
        row, o = image[y], out[y]
        for x in range(row.shape[0]):
            g = np.float32(row[x, 0]) * w0 + np.float32(row[x, 1]) * w1 + np.float32(row[x, 2]) * w2
            o[x] = g * scale - half


@njit(cache=True, nogil=True)
def plane_family(cos_in, w, d0, d1, out):
    """Planes d0..d1-1 of a family (``planesweep.tilted_plane_hypotheses``): out[d] (H,W)
    float32 = cos_in (H,W) float64 times w[d] (D,) float64 where cos_in > 0, else -1."""
    H, W = cos_in.shape
    for d in range(d0, d1):
        wd = w[d]
        for y in range(H):
            c, o = cos_in[y], out[d, y]
            for x in range(W):
                o[x] = np.float32(c[x] * wd) if c[x] > 0 else np.float32(-1.0)


@njit(cache=True, nogil=True)
def band_planes(centres, half, t, q_lo, q_hi, y0, y1, out):
    """Rows y0..y1-1 of a finer stage's bands (``PlaneSweepEstimator._bands``): band b's
    hypothesis j is ``c + t[j] * half`` with ``c`` = centres[b] (B,H,W) float32 kept within
    ``[q_lo + half, q_hi - half]``; half (H,W), t (D,) float32 -> out (B*D,H,W)."""
    B, D = centres.shape[0], t.shape[0]
    lo, hi = np.float32(q_lo), np.float32(q_hi)
    for b in range(B):
        for y in range(y0, y1):
            c_row, h_row = centres[b, y], half[y]
            for j in range(D):
                o, tj = out[b * D + j, y], t[j]
                for x in range(c_row.shape[0]):
                    h = h_row[x]
                    c = max(min(c_row[x], hi - h), lo + h)
                    o[x] = c + tj * h


def run_tasks(fn, tasks: list[tuple], threads: int) -> None:
    """Call ``fn(*task)`` for every task on ``threads`` threads, each taking the next task when
    it is done with one (``fn`` should release the GIL). Exceptions propagate."""
    threads = max(1, min(int(threads), len(tasks)))
    if threads == 1:
        for t in tasks:
            fn(*t)
        return
    counter = itertools.count()
    errors: list[BaseException] = []

    def work() -> None:
        try:
            i = next(counter)  # itertools.count hands each index to one thread
            while i < len(tasks) and not errors:
                fn(*tasks[i])
                i = next(counter)
        except BaseException as e:  # noqa: BLE001 (re-raised in the caller)
            errors.append(e)

    pool = [threading.Thread(target=work, daemon=True) for _ in range(threads - 1)]
    for t in pool:
        t.start()
    work()
    for t in pool:
        t.join()
    if errors:
        raise errors[0]


def run_blocks(fn, n: int, threads: int, head: tuple = (), tail: tuple = ()) -> None:
    """``fn(*head, i0, i1, *tail)`` for about 8 blocks per thread covering range(n) (none empty),
    on ``threads`` threads (:func:`run_tasks`)."""
    edges = np.linspace(0, n, min(n, 8 * max(1, threads)) + 1).round().astype(int)
    run_tasks(fn, [(*head, int(a), int(b), *tail) for a, b in zip(edges[:-1], edges[1:]) if b > a], threads)


def split_work(D: int, H: int, threads: int, radius: int) -> list[tuple[int, int, int, int]]:
    """Blocks (d0, d1, y0, y1) covering D hypotheses x H rows: whole columns of hypotheses while
    there are enough of them for every thread to take several blocks, else bands of rows (a band
    warps the ``radius`` rows beyond each of its edges again, so bands stay tall)."""
    want = 8 * max(1, threads)
    if D >= want:
        per = D // want
        return [(d, min(D, d + per), 0, H) for d in range(0, D, per)]
    bands = max(1, min(math.ceil(want / D), H // max(8 * radius, 32)))
    edges = np.linspace(0, H, bands + 1).round().astype(int)
    return [(d, d + 1, int(a), int(b)) for d in range(D) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def warm_up() -> None:
    """Compile or load from numba's cache every kernel (the first call's start-up cost), with the
    argument types the estimator passes."""
    f32 = np.float32
    src, ref = np.zeros((4, 4), f32), np.zeros((4, 4), f32)
    hyp, seen = np.ones((2, 4, 4), f32), np.zeros((2, 4, 4), np.uint8)
    best = np.zeros((2, 2, 4, 4), f32)
    sweep_source(src, np.eye(3), np.ones(3), hyp, 0, 2, 0, 4, ref, ref, ref, 1, 0.01, f32(0), f32(1), True, 0.0,
                 best, seen)
    filter_scores(best, 0, 2, 1, 1, best[1])
    out = [np.empty((4, 4), f32) for _ in range(5)]
    pick_winners(best[1], seen, hyp, 1, 0.05, 0, 4, *out)
    grey_rows(np.zeros((4, 4, 3), np.uint8), 0, 4, src)
    plane_family(np.ones((4, 4)), np.ones(2), 0, 2, hyp)
    band_planes(hyp, src, np.ones(2, f32), 0.1, 1.0, 0, 4, np.empty((4, 4, 4), f32))
