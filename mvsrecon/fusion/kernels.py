"""Compiled CPU kernels of depth-map fusion (numba), cached on disk.

:func:`fuse_pixels` does in one pass what the torch backend does one tensor operation (one pass
over memory) at a time, with the same arithmetic in float64 registers: per reference pixel, the
round trip through every source, the check, and for a kept pixel the means and the marks on the
source pixels it consumed; parallel over blocks of pixels, the sources read in place from the
banks of a :class:`~mvsrecon.fusion.workspace.ViewBank`. Arguments come in named tuples, so that
a swapped one fails to compile, never passes silently. :func:`round_trip`: the per-pair round
trip alone (for tests against ``reproject``).
"""
from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

# IEEE semantics but for the order of operations: fused multiply-adds, reassociation, reciprocal
# multiplication (no 'nnan'/'ninf': the kernels rely on +inf for "no agreement").
_FAST = {"nsz", "arcp", "contract", "reassoc"}
# numba's threading layers, preferred first (for a fusion run): OpenMP, else numba's own pool;
# TBB last, as the too-old copies on many machines only warn
THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

Reference = namedtuple("Reference", "depth rgb attr rot t")
Reference.__doc__ = """The reference view: depth (H,W), rgb (H,W,3) uint8, attr (H,W,A) (confidence,
and with A = 4 the normal), rot (3,3) camera-to-world rotation, t (3,) world-to-camera translation."""
Sources = namedtuple("Sources", "slots sizes rot inv rgb attr")
Sources.__doc__ = """S sources in banks of B slots: source j is slot slots[j], of size sizes[j] = (H_j,
W_j), camera-to-world rotation rot[j] (3,3); the banks: inv (B,Hm,Wm) signed inverse depth
(:func:`signed_inverse`), rgb (B,Hm,Wm,3) uint8, attr (B,Hm,Wm,A) as in :class:`Reference`."""
RoundTrip = namedtuple("RoundTrip", "fwd ft back bt kinv")
RoundTrip.__doc__ = """``geometry.consistency.round_trip_maps`` (float64) of S sources: fwd (S,3,3), ft
(S,3) a reference pixel times its depth to the source's homogeneous pixel (``K_src R K_ref^-1``,
``K_src t``); back (S,3,3), bt (S,3) the way back; kinv (3,3) the reference's K^-1."""
Options = namedtuple("Options", "dynamic thr_a thr_b min_views max_spread tiny average mark_radius")
Options.__doc__ = """dynamic: a source agrees at level m when ``max(err * thr_a, dd * thr_b) < m``, a
pixel is kept when for some m in min_views..S at least m sources agree at level m; static: a source agrees
when ``err < thr_a`` and ``dd < thr_b``, kept when at least min_views do. tiny: the smallest normal
float of the banks' dtype; the rest as in ``FusionConfig`` (mark_radius less ``MARK_SLACK``)."""
Outputs = namedtuple("Outputs", "keep agree xyz attr ref_normal mark")
Outputs.__doc__ = """Per pixel (N): keep (N,) bool and, where kept, agree (N,S) bool (dynamic: at level
S), xyz (N,3) the point in the reference camera frame, attr (N,3+A) the means of rgb, confidence
(and A = 4: normal in world), ref_normal (N,3) the reference's world normal; mark (S,Hm*Wm) uint8:
1 at the source pixels consumed, or shape (0, 1) for none (threads may set a byte, always to 1)."""
Records = namedtuple("Records", "xyz rgb normal confidence counts vis origin")
Records.__doc__ = """K points: xyz (K,3) world, rgb (K,3) uint8, normal (K,3) or (0,3) for none, confidence
(K,), counts (K,) views per point, vis (V,) their indices point after point, origin (K,2) (view, pixel)."""


@njit(cache=True, inline="always")
def _round_half_even(v):
    """round(v) with ties to even, as torch.round."""
    r = math.floor(v + 0.5)
    if r - v == 0.5 and int(r) & 1:  # a tie rounded up to an odd number: to the even one below
        r -= 1.0
    return r


@njit(cache=True, inline="always", fastmath=_FAST)
def _round_trip_one(xr, yr, z, fwd, ft, back, bt, j, kinv, inv, b, H, W, max_spread, tiny):
    """One reference pixel (xr, yr) with z-depth z through source j (the fields of a
    :class:`RoundTrip`, indexed in place: a slice per pair would cost an atomic reference count),
    slot b of the signed inverse depths inv (B,Hm,Wm), of size H x W, and back. Returns
    (err, dd, ax, ay, X0, X1, X2): reprojection error (pixels) and relative depth difference
    (both +inf where the round trip is invalid: behind a camera, outside the source, no depth
    there), the source position the depth was read at, and the source's point in the reference
    camera frame (0 where invalid). The depth is read as ``sample_depth`` reads it.
    """
    hx, hy = xr * z, yr * z
    p0 = fwd[j, 0, 0] * hx + fwd[j, 0, 1] * hy + fwd[j, 0, 2] * z + ft[j, 0]
    p1 = fwd[j, 1, 0] * hx + fwd[j, 1, 1] * hy + fwd[j, 1, 2] * z + ft[j, 1]
    zs = fwd[j, 2, 0] * hx + fwd[j, 2, 1] * hy + fwd[j, 2, 2] * z + ft[j, 2]
    rden = 1.0 / max(zs, 1e-12)
    x = p0 * rden
    y = p1 * rden
    if not zs > 0.0:
        return np.inf, np.inf, x, y, 0.0, 0.0, 0.0
    iv = 0.0
    ax, ay = x, y
    fast = False
    if H > 1 and W > 1 and x >= 0.0 and x <= W - 1 and y >= 0.0 and y <= H - 1:
        x0 = min(int(math.floor(x)), W - 2)
        y0 = min(int(math.floor(y)), H - 2)
        v00 = np.float64(inv[b, y0, x0])
        if v00 > 0.0:  # a smooth block: four valid corners that agree, plain bilinear
            fx, fy = x - x0, y - y0
            iv = ((1.0 - fx) * (1.0 - fy) * v00 + fx * (1.0 - fy) * abs(inv[b, y0, x0 + 1])
                  + (1.0 - fx) * fy * abs(inv[b, y0 + 1, x0]) + fx * fy * abs(inv[b, y0 + 1, x0 + 1]))
            fast = True
    if not fast and x > -0.5 and x < W - 0.5 and y > -0.5 and y < H - 0.5:
        # the corners that agree with the nearest pixel (edges, holes, outliers, borders)
        x0f, y0f = math.floor(x), math.floor(y)
        fx, fy = x - x0f, y - y0f
        k = int(_round_half_even(x) - x0f) + 2 * int(_round_half_even(y) - y0f)
        cxk = int(x0f) + (k & 1)
        cyk = int(y0f) + (k >> 1)
        anchor = 0.0
        if cxk >= 0 and cxk <= W - 1 and cyk >= 0 and cyk <= H - 1:
            anchor = abs(np.float64(inv[b, cyk, cxk]))
        if anchor > 0.0:
            tot, sv, sx, sy = 0.0, 0.0, 0.0, 0.0
            for c in range(4):
                cx = int(x0f) + (c & 1)
                cy = int(y0f) + (c >> 1)
                if cx < 0 or cx > W - 1 or cy < 0 or cy > H - 1:
                    continue
                v = abs(np.float64(inv[b, cy, cx]))
                if not (v > 0.0 and abs(v - anchor) <= max_spread * anchor):
                    continue
                w = (fx if c & 1 else 1.0 - fx) * (fy if c >> 1 else 1.0 - fy)
                tot += w
                sv += w * v
                sx += w * cx
                sy += w * cy
            if tot > 0.0:
                rt = 1.0 / max(tot, tiny)
                iv = sv * rt
                ax, ay = sx * rt, sy * rt
    if not iv > 0.0:
        return np.inf, np.inf, ax, ay, 0.0, 0.0, 0.0
    ds = 1.0 / max(iv, tiny)
    sx_, sy_ = ax * ds, ay * ds
    q0 = back[j, 0, 0] * sx_ + back[j, 0, 1] * sy_ + back[j, 0, 2] * ds + bt[j, 0]
    q1 = back[j, 1, 0] * sx_ + back[j, 1, 1] * sy_ + back[j, 1, 2] * ds + bt[j, 1]
    q2 = back[j, 2, 0] * sx_ + back[j, 2, 1] * sy_ + back[j, 2, 2] * ds + bt[j, 2]
    if not q2 > 0.0:
        return np.inf, np.inf, ax, ay, 0.0, 0.0, 0.0
    X0 = kinv[0, 0] * q0 + kinv[0, 1] * q1 + kinv[0, 2] * q2
    X1 = kinv[1, 0] * q0 + kinv[1, 1] * q1 + kinv[1, 2] * q2
    X2 = kinv[2, 0] * q0 + kinv[2, 1] * q1 + kinv[2, 2] * q2
    rb = 1.0 / max(q2, 1e-12)
    ex, ey = q0 * rb - xr, q1 * rb - yr
    return math.sqrt(ex * ex + ey * ey), abs(q2 - z) / z, ax, ay, X0, X1, X2


@njit(cache=True, parallel=True)
def round_trip(px, py, d, maps, inv, max_spread, tiny, at_out, pt_out, err_out, dd_out):
    """Reference pixels (px, py) (N,) with z-depths d (N,) through one source and back (what
    :func:`fuse_pixels` does per pair, with the same outputs as ``geometry.consistency.reproject``).

    maps: a :class:`RoundTrip` of that one source; inv (1,H,W) its signed inverse depth
    (:func:`signed_inverse`). Writes at_out (2,N), pt_out (3,N), err_out (N,), dd_out (N,).
    """
    fwd, ft, back, bt, kinv = maps
    for n in prange(d.shape[0]):
        e, q, ax, ay, X0, X1, X2 = _round_trip_one(np.float64(px[n]), np.float64(py[n]), np.float64(d[n]), fwd, ft,
                                                   back, bt, 0, kinv, inv, 0, inv.shape[1], inv.shape[2], max_spread,
                                                   tiny)
        err_out[n], dd_out[n] = e, q
        at_out[0, n], at_out[1, n] = ax, ay
        pt_out[0, n], pt_out[1, n], pt_out[2, n] = X0, X1, X2


@njit(cache=True, parallel=True, fastmath=_FAST)
def fuse_pixels(idx, ref, src, maps, opt, out):
    """Check and fuse N reference pixels against S sources in one pass per (pixel, source) pair.

    idx (N,) flat pixels (y * W + x) of the :class:`Reference` ``ref``; ``src`` the
    :class:`Sources`, ``maps`` their :class:`RoundTrip`, ``opt`` the :class:`Options`; writes the
    :class:`Outputs` ``out``. A kept pixel's agreeing sources consume the source pixel nearest to
    where their depth was read and, with mark_radius > 0.5, every pixel less than mark_radius from
    there along both axes (1: the four pixels it was interpolated from).
    """
    ref_depth, ref_rgb, ref_attr, rot_ref = ref.depth, ref.rgb, ref.attr, ref.rot
    slots, sizes, rot_src, inv, rgb, attr = src
    fwd, ft, back, bt, kinv = maps
    dynamic, thr_a, thr_b, min_views, max_spread, tiny, average, mark_radius = opt
    keep, agree, xyz, attr_out, ref_normal, mark = out
    N = idx.shape[0]
    S = slots.shape[0]
    A = ref_attr.shape[2]
    W_ref = ref_depth.shape[1]
    bar = np.float64(S) if dynamic else 1.0  # a pair agrees when its level is below this
    block = 512
    for blk in prange((N + block - 1) // block):
        lo, hi = blk * block, min(N, (blk + 1) * block)
        P = hi - lo
        level = np.empty((P, S))
        at_x = np.empty((P, S))  # where each agreeing source's depth was read (what it marks)
        at_y = np.empty((P, S))
        sums = np.zeros((P, 6 + A))  # the agreeing sources' points, colours and attributes
        count = np.ones(P)  # the reference and its agreeing sources
        hist = np.zeros(S + 2, np.int64)
        # sources outer, pixels inner: one source's maps at a time in the cache, and the
        # agreeing pairs' contributions read while they are
        for j in range(S):
            H, W, b = sizes[j, 0], sizes[j, 1], slots[j]
            for n in range(lo, hi):
                i = n - lo
                yr = idx[n] // W_ref
                xr = idx[n] - yr * W_ref
                e, q, ax, ay, X0, X1, X2 = _round_trip_one(np.float64(xr), np.float64(yr),
                                                           np.float64(ref_depth[yr, xr]), fwd, ft, back, bt, j,
                                                           kinv, inv, b, H, W, max_spread, tiny)
                lv = max(e * thr_a, q * thr_b) if dynamic else (0.0 if (e < thr_a and q < thr_b) else np.inf)
                level[i, j] = lv
                if not lv < bar:
                    continue
                count[i] += 1.0
                sums[i, 0] += X0
                sums[i, 1] += X1
                sums[i, 2] += X2
                at_x[i, j], at_y[i, j] = ax, ay
                xn, yn = _round_half_even(ax), _round_half_even(ay)
                xi = int(min(max(xn, 0.0), W - 1.0))
                yi = int(min(max(yn, 0.0), H - 1.0))
                for c in range(3):
                    sums[i, 3 + c] += rgb[b, yi, xi, c]
                sums[i, 6] += attr[b, yi, xi, 0]
                if A == 4:
                    n0, n1, n2 = attr[b, yi, xi, 1], attr[b, yi, xi, 2], attr[b, yi, xi, 3]
                    for c in range(3):
                        sums[i, 7 + c] += rot_src[j, c, 0] * n0 + rot_src[j, c, 1] * n1 + rot_src[j, c, 2] * n2
        for n in range(lo, hi):
            i = n - lo
            ok = False
            if dynamic:  # for some m in min_views..S at least m sources agree at level m
                # hist[b]: sources whose smallest passing level is b (level < m iff floor(level) + 1 <= m)
                hist[:] = 0
                for j in range(S):
                    if level[i, j] < bar:
                        hist[int(level[i, j]) + 1] += 1
                k = 0
                for m in range(1, min(min_views, S + 1)):  # hist has S + 2 bins
                    k += hist[m]
                for m in range(min_views, S + 1):
                    k += hist[m]
                    if k >= m:
                        ok = True
                        break
            else:
                ok = count[i] - 1.0 >= min_views
            keep[n] = ok
            if not ok:
                continue
            # the reference's own point and attributes join the agreeing sources'
            yr = idx[n] // W_ref
            xr = idx[n] - yr * W_ref
            z = np.float64(ref_depth[yr, xr])
            X0 = kinv[0, 0] * xr * z + kinv[0, 1] * yr * z + kinv[0, 2] * z
            X1 = kinv[1, 0] * xr * z + kinv[1, 1] * yr * z + kinv[1, 2] * z
            X2 = kinv[2, 0] * xr * z + kinv[2, 1] * yr * z + kinv[2, 2] * z
            cv = count[i]
            if average:
                xyz[n, 0], xyz[n, 1], xyz[n, 2] = (X0 + sums[i, 0]) / cv, (X1 + sums[i, 1]) / cv, (X2 + sums[i, 2]) / cv
            else:
                xyz[n, 0], xyz[n, 1], xyz[n, 2] = X0, X1, X2
            for c in range(3):
                attr_out[n, c] = (ref_rgb[yr, xr, c] + sums[i, 3 + c]) / cv
            attr_out[n, 3] = (ref_attr[yr, xr, 0] + sums[i, 6]) / cv
            if A == 4:
                n0, n1, n2 = ref_attr[yr, xr, 1], ref_attr[yr, xr, 2], ref_attr[yr, xr, 3]
                for c in range(3):
                    rn = rot_ref[c, 0] * n0 + rot_ref[c, 1] * n1 + rot_ref[c, 2] * n2
                    ref_normal[n, c] = rn
                    attr_out[n, 4 + c] = (rn + sums[i, 7 + c]) / cv
            for j in range(S):
                agree[n, j] = level[i, j] < bar
                if not (mark.shape[0] and level[i, j] < bar):
                    continue
                H, W = sizes[j, 0], sizes[j, 1]
                ax, ay = at_x[i, j], at_y[i, j]
                if mark_radius <= 0.5:  # the nearest pixel
                    xn, yn = _round_half_even(ax), _round_half_even(ay)
                    if xn >= 0 and xn <= W - 1 and yn >= 0 and yn <= H - 1:
                        mark[j, int(yn) * W + int(xn)] = 1
                else:  # every pixel less than mark_radius away along both axes (the nearest among them)
                    y_lo = max(0, int(math.floor(ay - mark_radius)) + 1)
                    y_hi = min(H - 1, int(math.ceil(ay + mark_radius)) - 1)
                    x_lo = max(0, int(math.floor(ax - mark_radius)) + 1)
                    x_hi = min(W - 1, int(math.ceil(ax + mark_radius)) - 1)
                    for cy in range(y_lo, y_hi + 1):
                        for cx in range(x_lo, x_hi + 1):
                            mark[j, cy * W + cx] = 1


@njit(cache=True)
def emit_points(idx, fused, ref, view_ids, rec):
    """Compact the kept pixels of :func:`fuse_pixels` (its :class:`Outputs` ``fused`` for the
    pixels idx (N,) of the :class:`Reference` ``ref``) into the :class:`Records` ``rec``, in one
    serial pass; view_ids (1+S,) the reference's and the sources' view indices. Writes
    K = keep.sum() records: rgb rounded half to even and clipped; normal (C = 7) the unit mean
    normal, or the reference's where the views cancel out; vis the reference first.
    """
    keep, agree, xyz, attr, ref_normal = fused.keep, fused.agree, fused.xyz, fused.attr, fused.ref_normal
    rot_ref, t_ref = ref.rot, ref.t
    out_xyz, out_rgb, out_normal, out_conf, out_counts, out_vis, out_origin = rec
    N, S = agree.shape
    C = attr.shape[1]
    k = 0
    v = 0
    for n in range(N):
        if not keep[n]:
            continue
        X0, X1, X2 = xyz[n, 0] - t_ref[0], xyz[n, 1] - t_ref[1], xyz[n, 2] - t_ref[2]
        for c in range(3):
            out_xyz[k, c] = rot_ref[c, 0] * X0 + rot_ref[c, 1] * X1 + rot_ref[c, 2] * X2
            out_rgb[k, c] = np.uint8(min(max(_round_half_even(attr[n, c]), 0.0), 255.0))
        out_conf[k] = attr[n, 3]
        if C == 7:
            m0, m1, m2 = attr[n, 4], attr[n, 5], attr[n, 6]
            norm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            if not norm > 1e-6:
                m0, m1, m2 = ref_normal[n, 0], ref_normal[n, 1], ref_normal[n, 2]
                norm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            norm = max(norm, 1e-12)
            out_normal[k, 0], out_normal[k, 1], out_normal[k, 2] = m0 / norm, m1 / norm, m2 / norm
        out_vis[v] = view_ids[0]
        v += 1
        for j in range(S):
            if agree[n, j]:
                out_vis[v] = view_ids[1 + j]
                v += 1
        out_counts[k] = 1 + agree[n].sum()
        out_origin[k, 0], out_origin[k, 1] = view_ids[0], idx[n]
        k += 1


def _assemble_signatures():
    """Explicit types for :func:`assemble_view`: its inputs come as C arrays, strided read-only
    views of a file's bytes, or slot views of a bank, and one compiled variant ('A' layout,
    read-only inputs) takes them all instead of one compile per combination."""
    from numba import types

    A = lambda dt, nd, ro=False: types.Array(dt, nd, "A", readonly=ro)  # noqa: E731
    f32 = types.float32
    return [types.void(A(f32, 2, True), A(f32, 2, True), A(f32, 3, True), A(types.uint8, 3, True),
                       A(dt, 2), A(types.uint8, 3), A(dt, 3)) for dt in (types.float32, types.float64)]


@njit(_assemble_signatures(), cache=True)
def assemble_view(depth_raw, conf_raw, normal_raw, image, depth, rgb, attr):
    """Copy one view's maps into place in one pass, cleaning them as fusion reads them.

    depth_raw (H,W), conf_raw (H,W) or (0,0) for none (all ones), normal_raw (H,W,3) or (0,0,3)
    for none, image (H,W,3) uint8: the maps as read (any strides: PFM rows are stored bottom-up).
    Writes depth (H,W) (NaN, inf and negative values -> 0 = invalid), rgb (H,W,3) uint8 and attr
    (H,W,A): the confidence (NaN -> 0), and with A = 4 the normal (NaN -> 0).
    """
    H, W = depth.shape
    has_conf = conf_raw.shape[0] > 0
    has_normal = normal_raw.shape[0] > 0 and attr.shape[2] == 4
    for y in range(H):
        for x in range(W):
            d = depth_raw[y, x]
            depth[y, x] = d if (d >= 0.0 and d < np.inf) else 0.0
            c = conf_raw[y, x] if has_conf else 1.0
            attr[y, x, 0] = 0.0 if c != c else c
            for k in range(3):
                rgb[y, x, k] = image[y, x, k]
            if has_normal:
                for k in range(3):
                    v = normal_raw[y, x, k]
                    attr[y, x, 1 + k] = 0.0 if v != v else v


def signed_inverse(inv: np.ndarray, smooth: np.ndarray) -> np.ndarray:
    """inv (H,W) inverse depth (0 = invalid), smooth (H-1,W-1) bool its smooth 2x2 blocks (see
    ``DepthLookup``) -> (H,W) the inverse depth, negated where the block with that top-left pixel
    is not smooth (or does not exist: last row and column). One array instead of two, so the
    kernel's fast path reads one cache line less: its sign says whether plain bilinear applies."""
    out = -inv
    h, w = smooth.shape
    out[:h, :w] = np.where(smooth, inv[:h, :w], -inv[:h, :w])
    return out


@njit(cache=True)
def set_bits(bits, flat):
    """Set bits ``flat`` (M,) int64 of the packed bit array ``bits`` (uint8, np.packbits order:
    the most significant bit of byte i is bit 8 * i)."""
    for i in range(flat.shape[0]):
        f = flat[i]
        bits[f >> 3] |= np.uint8(128 >> (f & 7))


def warm_up() -> None:
    """Load numba's machinery and the cached kernels (the first call's start-up cost)."""
    set_bits(np.zeros(1, np.uint8), np.zeros(1, np.int64))
