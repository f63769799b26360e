"""A weights-free multi-view plane-sweep depth estimator (compiled CPU kernels, or torch).

How it works, coarse to fine (scales 8x, 4x, 2x, 1x for a 1600 x 1200 view; the first stage is
the coarsest at which the longer side keeps ``min_coarse_side`` pixels):

1. **Hypotheses.** The first stage sweeps planes over the view's whole ``(near, far)`` range,
   uniform in inverse depth and as many as it takes for a close source's projection to move
   about half a pixel per plane (``coarse_step_px``, ``coarse_hypotheses``): fronto-parallel
   ones, plus a family tilted about the camera's x axis (``tilts_deg``: ground-like surfaces
   seen at a grazing angle, which fronto-parallel windows match badly; Gallup et al.'s
   multi-direction plane sweep). Each finer stage
   searches a per-pixel band of ``band`` previous steps either side of the upsampled estimate,
   like the cascade of the MVSFormer network, and two more bands around the nearest and the
   farthest previous estimate close by (``neighbour_radius``): beside a depth edge the coarser
   stage's wide windows fatten the front surface and upsampling blends the two sides, so a
   pixel's own band can miss its surface while a neighbour's holds it (the bands are plane
   families, step 4 picks the best). Because every hypothesis of a band is the
   previous surface shifted in inverse depth, a window compares the reference with the source
   warped through that surface, so finer stages follow slanted surfaces too.
2. **Photo-consistency.** For each source (accessed one at a time) the source's grey image is
   warped into the reference through every hypothesis (bilinear, ``grid_sample``'s sampling,
   :mod:`mvsrecon.geometry.warp`) and compared with the reference by zero-mean NCC over a
   ``(2r+1)^2`` window, computed with box filters (:mod:`mvsrecon.depth.ncc`).
3. **Occlusion-robust aggregation.** Per pixel and hypothesis a running best-``k`` of the
   sources' NCC is kept and averaged, so a source that is occluded or out of view there does not
   spoil the match (``top_k``: 1 at every stage by default: a surface that only one source sees
   then scores, and is trusted, as much as one that many see; with 2 its score is averaged with
   an occluded source's, and its confidence falls although its depth is right). Samples outside
   a source count as "no evidence" (NCC 0), not as a mismatch.
   The first stage's scores are box-filtered (``aggregate_radius``); finer stages use shiftable
   windows (``shift_radius``: each pixel takes the best window near it), which keeps depth edges
   from fattening.
4. **Winner-take-all** per pixel, refined by a parabola through the winner's and its
   neighbours' scores.
5. **Confidence** :func:`calibrated_confidence` = P(relative depth error < 1 %), a logistic
   model of cues from the cost curves, fitted on rendered scenes with exact ground truth.
6. **Normals** from the depth map (:func:`mvsrecon.geometry.normals.normals_from_depth`).

Two backends compute the same thing (``backend``, up to float round-off): ``"kernels"``, the CPU
default, runs steps 2-4 as compiled kernels (:mod:`.planesweep_kernels`: one pass per source that
warps, correlates and merges into the best-k, and one that filters and picks the winners; also the
hypotheses of step 1 and the grey images); ``"torch"`` runs them as tensor operations. The tests
hold the two to each other.

Memory is bounded: a stage holds ``k`` x hypotheses x pixels float32 scores; the torch backend
makes its temporaries per chunk of hypotheses (``chunk_pixels``), the kernels a few rows per
thread, one source at a time.
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..config import to_dict
from ..errors import EstimationError, InputError
from ..geometry.normals import normals_from_depth
from ..geometry.warp import (grid_rays, inside_grid, inside_image, project_inverse_depths,
                             resize_intrinsics, sample_grid, source_rays)
from .base import DepthResult, ViewData
from .ncc import RefWindows, box_mean, insert_best_k, ncc, reference_windows

ALGORITHM_VERSION = 4
"""Bumped whenever a change alters the output for the same settings (part of settings())."""

NO_EVIDENCE = 0.0
"""Score of a (pixel, hypothesis, source) whose sample falls outside the source or behind it:
the NCC of unrelated texture, not the worst possible, so that where a surface leaves some
sources' views the hypotheses that stay inside them are not preferred."""


@dataclass
class PlaneSweepConfig:
    """Settings of the plane-sweep estimator (all but ``chunk_pixels`` change the output)."""

    coarsest_scale: int = 8
    """Downsampling of the first stage; each later stage halves it, down to 1."""
    min_coarse_side: int = 128
    """...but the first stage's longer side is kept at least this long (small images start finer)."""
    coarse_step_px: float = 0.5
    """First-stage planes (per family, uniform in inverse depth over the range) are spaced so
    that a pixel's projection into a typical close source (the median of the three with the
    least parallax) moves about this far, in first-stage pixels, from one plane to the next..."""
    coarse_hypotheses: tuple[int, int] = (48, 160)
    """...with at least / at most this many planes per family."""
    tilts_deg: tuple[float, ...] = (60.0,)
    """Extra plane families at the first stage: normals tilted this far from the optical axis
    toward the image's down direction (60: a ground plane under a camera pitched 30 deg down)."""
    fine_hypotheses: int = 8
    """Hypotheses per band and pixel at each finer stage."""
    band: float = 2.0
    """Half-width of a finer stage's band, in steps of the stage before."""
    neighbour_radius: int = 2
    """Finer stages also search a band around the nearest and one around the farthest estimate
    of the stage before within this many of its pixels (0: only the band around the pixel's own)."""
    final_stages: int = 1
    """Stages at full resolution (each narrows the previous one's band)."""
    window_radius: int = 2
    """NCC window radius (side 2r+1) at every stage."""
    top_k: tuple[int, int] = (1, 1)
    """Best sources averaged per pixel and hypothesis: (first stage, finer stages)."""
    aggregate_radius: int = 2
    """Box filter over the first stage's scores before its winner is taken (0: none)."""
    shift_radius: int = 2
    """Shiftable windows at finer stages: best score within this radius (0: none)."""
    min_std: float = 0.005
    """Windows with a grey standard deviation below this (grey in [0,1]) carry no evidence (with
    0.01 the 5x5 windows left smooth real surfaces, wallpaper and fur, without a depth:
    bench/README.md, real photos)."""
    refine_iterations: int = 0
    """Propagation passes after the last stage, at full resolution (0: none), as PatchMatch stereo
    propagates: each pass scores, with the finer stages' cost (NCC of the best source, shiftable
    windows), the pixel's own surface and the planes of the neighbours ``refine_radii`` pixels to
    the left, right, above and below, extrapolated to the pixel, and takes a neighbour's plane
    where it scores ``refine_margin`` better: a surface that the coarser stages' wide windows hid
    beside an occluding edge (the halo of the front surface) is recovered from the pixels beyond
    the halo."""
    refine_radii: tuple[int, ...] = (3, 9)
    """Distances (full-resolution pixels) of the neighbours whose planes a propagation pass tries
    (four per distance)."""
    refine_margin: float = 0.01
    """How much better (NCC) a neighbour's plane must score than the pixel's own surface to
    replace it: the candidates are as noisy as the estimate, and without a margin the best of
    several near-equal ones is mostly the luckiest (on the tests' plane scene a margin of 0 made
    the median error of the confident pixels 15 % larger, 0.01 left it as it was)."""
    temperature: float = 0.05
    """Soft-max temperature over NCC scores for the probability-mass confidence cue."""
    chunk_pixels: int = 1 << 18
    """Hypotheses x pixels per chunk of work of the torch backend (speed and memory only, not
    the output)."""
    backend: str = "kernels"
    """How the sweep runs: "kernels" (compiled CPU kernels, :mod:`.planesweep_kernels`) or
    "torch" (tensor operations); the same output up to float rounding."""

    def validate(self) -> None:
        if (self.coarsest_scale < 1 or len(self.coarse_hypotheses) != 2 or min(self.coarse_hypotheses) < 2
                or self.coarse_hypotheses[0] > self.coarse_hypotheses[1] or self.coarse_step_px <= 0
                or self.fine_hypotheses < 2 or self.final_stages < 1 or self.neighbour_radius < 0):
            raise InputError("plane-sweep settings out of range",
                             fix="coarsest_scale >= 1, coarse_hypotheses = (min, max) with 2 <= min <= max, "
                                 "coarse_step_px > 0, fine_hypotheses >= 2, final_stages >= 1, "
                                 "neighbour_radius >= 0")
        if len(self.top_k) != 2 or min(self.top_k) < 1 or self.window_radius < 1 or self.band <= 0:
            raise InputError("plane-sweep settings out of range",
                             fix="top_k = (first stage, finer stages) >= 1, window_radius >= 1, band > 0")
        if any(not -89.0 <= t <= 89.0 for t in self.tilts_deg) or self.chunk_pixels < 1:
            raise InputError("plane-sweep settings out of range",
                             fix="tilts_deg within [-89, 89], chunk_pixels >= 1")
        if not 0 <= self.refine_iterations <= 16 or not self.refine_radii or any(
                not 1 <= r <= 256 for r in self.refine_radii) or not 0 <= self.refine_margin <= 2:
            raise InputError("plane-sweep propagation settings out of range",
                             fix="refine_iterations in [0, 16], refine_radii a non-empty list of pixel distances "
                                 "in [1, 256], refine_margin in [0, 2]")
        if self.backend not in ("kernels", "torch"):
            raise InputError(f"unknown plane-sweep backend {self.backend!r}", fix="use kernels or torch")

    def scales(self, width: int, height: int) -> list[int]:
        """Downsampling factor of each stage for a (width, height) reference, coarsest first."""
        s = self.coarsest_scale
        while s > 1 and max(width, height) / s < self.min_coarse_side:
            s //= 2
        out = [s]
        while s > 1:
            s = max(1, s // 2)
            out.append(s)
        return out + [1] * (self.final_stages - 1)


# --------------------------------------------------------------------------- confidence

CONFIDENCE_FEATURES = ("score", "coarse_score", "coarse_mass", "fine_mass", "disagreement", "sources")
"""The cues of :func:`calibrated_confidence`, in the order of ``CONFIDENCE_MODEL["weights"]``."""

CONFIDENCE_MODEL = {
    "target": "P(|depth - true depth| / true depth < 0.01)",
    "weights": [46.6324, 4.8017, 0.9171, 2.9817, -0.3498, 0.0659],
    "bias": -50.3831,
    "fitted_on": "bench/depth_planesweep.py --calibrate: objects/room/facade seeds 10-11 640x480 and "
                 "seed 10 320x240, 10 sources, 27 views, with window_radius 3, neighbour_radius 1 and min_std 0.01",
}
"""Logistic-regression weights of :func:`calibrated_confidence`, fitted by
``python bench/depth_planesweep.py --calibrate`` on rendered scenes with seeds the tests do not
use (its reliability table on held-out scenes is in bench/README.md). Refit after any change that
alters the cost curves (and bump ALGORITHM_VERSION), and keep the fit whose fused F is higher: a
refit with the current windows (radius 2) and neighbour bands (radius 2) fused to a lower F on the
completeness scenes than this one (bench/README.md)."""


def confidence_features(score: torch.Tensor, coarse_score: torch.Tensor, coarse_mass: torch.Tensor,
                        fine_mass: torch.Tensor, disagreement: torch.Tensor,
                        sources: torch.Tensor) -> torch.Tensor:
    """Stack the cues, transformed, into (F,H,W) (F = len(CONFIDENCE_FEATURES)).

    score (H,W) final winning NCC score in [-1,1]; coarse_score (H,W) first-stage winning score;
    coarse_mass (H,W) first-stage soft-max probability within one step of the winner (is the
    match unique over the whole range?); fine_mass (H,W) the same at the last stage;
    disagreement (H,W) |final - upsampled first-stage inverse depth| in first-stage steps;
    sources (H,W) how many sources see the winning hypothesis.
    """
    return torch.stack([score, coarse_score, coarse_mass, fine_mass,
                        torch.log1p(disagreement.clamp(min=0, max=1e3)),
                        sources.float().clamp(max=3.0) / 3.0])


def calibrated_confidence(features: torch.Tensor, model: dict | None = None) -> torch.Tensor:
    """P(relative depth error < 1 %) under the logistic model: features (F,H,W) -> (H,W) in [0,1].

    Why this target: fusion accepts a depth when its neighbours agree within 1 % (its
    ``max_depth_diff``), and MVSFormer's confidence is the probability mass the network puts on
    its winning hypothesis bins, whose last-stage width is of that order; so with ``--conf 0.5``
    both estimators keep the pixels that are more likely than not right to about 1 %. The model
    is fitted on rendered scenes, whose images are noise-free; on real photos the NCC of a correct
    match is lower, so this confidence errs on the cautious side there.
    """
    m = CONFIDENCE_MODEL if model is None else model
    w = torch.tensor(m["weights"], dtype=features.dtype).reshape(-1, 1, 1)
    return torch.sigmoid((features * w).sum(0) + m["bias"])


# --------------------------------------------------------------------------- images and cameras


def _grey(image: np.ndarray, what: str, threads: int = 0) -> torch.Tensor:
    """(H,W,3) / (H,W,4) / (H,W,1) / (H,W) image -> (H,W) float32 grey in [-0.5, 0.5]; with
    ``threads`` > 0 an 8-bit colour image converts by a compiled kernel on that many threads
    (one pass instead of four tensor operations; the same values up to float rounding)."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = a[..., :3]
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    elif a.ndim != 2:
        raise EstimationError(f"{what}: image of shape {a.shape} is not (H,W,3) RGB",
                              fix="pass RGB uint8 images")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise EstimationError(f"{what}: image of shape {a.shape} is too small", fix="pass the full image")
    if threads > 0 and a.dtype == np.uint8 and a.ndim == 3:
        from . import planesweep_kernels as kern

        rgb = np.ascontiguousarray(image)  # all channels (the kernel reads the first three): one compiled layout
        out = np.empty(a.shape[:2], np.float32)
        kern.run_blocks(kern.grey_rows, a.shape[0], threads, (rgb,), (out,))
        return torch.from_numpy(out)
    if a.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif a.dtype == np.uint16:
        scale = 1.0 / 65535.0
    elif np.issubdtype(a.dtype, np.floating):
        finite = a[np.isfinite(a)]
        scale = 1.0 if finite.size == 0 or finite.max() <= 1.5 else 1.0 / 255.0
    else:
        raise EstimationError(f"{what}: image dtype {a.dtype} is not supported", fix="pass RGB uint8 images")
    t = torch.from_numpy(np.array(a, dtype=np.float32))
    if t.dim() == 3:
        t = t @ torch.tensor([0.299, 0.587, 0.114])  # H,W
    t = t * scale
    if a.dtype.kind == "f":  # integer images have no NaN or inf to clean
        t = torch.nan_to_num(t, nan=0.0, posinf=1.0, neginf=0.0)
    return t - 0.5


def _resize(grey: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(H,W) -> (h,w) for size (w,h), antialiased (area-like when shrinking)."""
    H, W = grey.shape
    if (W, H) == size:
        return grey
    return F.interpolate(grey[None, None], size=(size[1], size[0]), mode="bilinear",
                         align_corners=False, antialias=True)[0, 0]


def _level_size(width: int, height: int, scale: int) -> tuple[int, int]:
    return max(2, round(width / scale)), max(2, round(height / scale))


def _check_camera(view: ViewData, what: str) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(view.K, dtype=np.float64)
    T = np.asarray(view.T, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4) or not (np.isfinite(K).all() and np.isfinite(T).all()):
        raise EstimationError(f"{what}: K must be a finite 3x3 and T a finite 4x4 matrix",
                              fix="check the camera model of this view")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-3:
        raise EstimationError(f"{what}: K needs positive focal lengths and T a rotation",
                              fix="check the camera model of this view")
    return K, T


def _check_range(depth_range, name: str) -> tuple[float, float]:
    try:
        near, far = (float(v) for v in depth_range)
    except (TypeError, ValueError) as e:
        raise EstimationError(f"view {name!r}: depth range {depth_range!r} is not (near, far)",
                              fix="pass two numbers 0 < near < far") from e
    if not (math.isfinite(near) and math.isfinite(far)) or near <= 0 or far <= near:
        raise EstimationError(
            f"view {name!r}: depth range ({near}, {far}) is empty, inverted or not positive",
            fix="the range must satisfy 0 < near < far; recompute the scene's depth ranges")
    return near, far


def overlap_and_parallax(K_ref: np.ndarray, K_src: np.ndarray, T_rel: np.ndarray,
                         ref_size: tuple[int, int], src_size: tuple[int, int],
                         q_lo: float, q_hi: float, n: int = 24, m: int = 9) -> tuple[float, float]:
    """How much a source can tell about the reference's depth in a range of inverse depths.

    K_ref, K_src (3,3), T_rel (4,4) reference-to-source, sizes (W,H), inverse-depth range ->
    (overlap: fraction of an n x n x m sample of the reference frustum that lands inside the
    source, parallax: the largest shift in source pixels of a sampled reference pixel between
    the two ends of the range).
    """
    W, H = ref_size
    Ws, Hs = src_size
    ys = torch.linspace(0, H - 1, n, dtype=torch.float64).round()
    xs = torch.linspace(0, W - 1, n, dtype=torch.float64).round()
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    pix = torch.stack([x, y, torch.ones_like(x)]).reshape(3, -1)  # 3,nn
    R, t = torch.from_numpy(T_rel[:3, :3]), torch.from_numpy(T_rel[:3, 3])
    Ks = torch.from_numpy(K_src)
    a = (Ks @ R @ torch.linalg.inv(torch.from_numpy(K_ref)) @ pix).reshape(3, n, n)  # 3,n,n
    b = Ks @ t  # 3
    q = torch.linspace(q_lo, q_hi, m, dtype=a.dtype).reshape(m, 1, 1)  # m,1,1
    xy, front = project_inverse_depths(a, b, q, eps=1e-9)  # (m,n,n,2), (m,n,n)
    inside = front & inside_image(xy, Ws, Hs)  # m,n,n
    overlap = float(inside.double().mean())
    both = front[0] & front[-1]  # n,n
    if not inside.any() or not both.any():
        return overlap, 0.0 if not inside.any() else float("inf")
    return overlap, float((xy[-1] - xy[0]).norm(dim=-1)[both].max())


def tilted_plane_hypotheses(K: torch.Tensor, tilt_deg: float, D: int, size: tuple[int, int],
                            q_lo: float, q_hi: float, min_ratio: float = 0.3, threads: int = 0) -> torch.Tensor:
    """Inverse depths of a family of parallel planes, per pixel.

    K (3,3) intrinsics of a (W,H) image; planes ``n^T X = d`` with ``n = (0, sin t, cos t)`` in
    the camera frame (t = 0: fronto-parallel) -> (D,H,W) inverse depths ``q = (n . K^-1 u) / d``
    with ``1/d`` uniform over the values that put the pixels, whose rays meet the planes at
    least ``min_ratio`` as squarely as the squarest ray, inside ``[q_lo, q_hi]``. Pixels whose
    ray does not meet the planes in front of the camera get -1 (out of every range). With
    ``threads`` > 0 the (D,H,W) planes are written by a compiled kernel on that many threads (the
    same values).
    """
    W, H = size
    t = math.radians(tilt_deg)
    n = torch.tensor([0.0, math.sin(t), math.cos(t)], dtype=torch.float64)
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                          indexing="ij")
    rays = torch.linalg.inv(K.to(torch.float64)) @ torch.stack([x, y, torch.ones_like(x)]).reshape(3, -1)
    cos_in = (n @ rays).reshape(H, W)  # H,W
    top = float(cos_in.max())
    if top <= 0:
        return torch.full((D, H, W), -1.0)
    low = max(float(cos_in[cos_in > 0].min()), min_ratio * top)
    w = torch.linspace(q_lo / top, q_hi / low, D, dtype=torch.float64).reshape(D, 1, 1)
    if threads > 0:
        from . import planesweep_kernels as kern

        out = np.empty((D, H, W), np.float32)
        kern.run_blocks(kern.plane_family, D, threads, (cos_in.contiguous().numpy(), w.reshape(D).numpy()), (out,))
        return torch.from_numpy(out)
    q = cos_in.unsqueeze(0) * w  # D,H,W
    return torch.where(cos_in.unsqueeze(0) > 0, q, torch.full_like(q, -1.0)).float()


def _one_sided_gradient(q: np.ndarray, axis: int) -> np.ndarray:
    """(H,W) float64 derivative of q along ``axis``: of the backward and forward differences the
    smaller in magnitude (beside a depth edge the difference across it is left out, so a pixel at
    the edge keeps its own surface's slope)."""
    d = np.diff(q, axis=axis)
    pad = [(0, 0), (0, 0)]
    pad[axis] = (1, 0)
    back = np.pad(d, pad, mode="edge")
    pad[axis] = (0, 1)
    fwd = np.pad(d, pad, mode="edge")
    return np.where(np.abs(back) < np.abs(fwd), back, fwd)


def propagation_hypotheses(q: torch.Tensor, radii: Sequence[int], q_lo: float, q_hi: float) -> torch.Tensor:
    """The hypotheses of a propagation pass: q (H,W) inverse depths -> (1 + 4 len(radii), H, W)
    float32: q itself, then for each radius r and each of the offsets o = (-r, 0), (r, 0),
    (0, -r), (0, r), the plane of the neighbour n = p + o (cut to the image) extrapolated to the
    pixel p: ``q(n) - o . grad q(n)`` (the inverse depth of a plane is affine in the pixel
    coordinates, so on a plane this is exact; the gradient is :func:`_one_sided_gradient`'s),
    within [q_lo, q_hi]. As every hypothesis map of the sweep, a map is a surface: a window
    around p is warped through the map's values at its pixels, which in a halo narrower than r
    are all the plane beyond it."""
    qn = q.double().numpy()
    H, W = qn.shape
    out = [qn]
    gx, gy = _one_sided_gradient(qn, 1), _one_sided_gradient(qn, 0)
    ys, xs = np.arange(H)[:, None], np.arange(W)[None, :]
    for r in radii:
        for ox, oy in ((-r, 0), (r, 0), (0, -r), (0, r)):
            ny, nx = np.clip(ys + oy, 0, H - 1), np.clip(xs + ox, 0, W - 1)  # H,1 and 1,W
            out.append(qn[ny, nx] - (nx - xs) * gx[ny, nx] - (ny - ys) * gy[ny, nx])
    return torch.from_numpy(np.clip(np.stack(out), q_lo, q_hi).astype(np.float32))


# --------------------------------------------------------------------------- the estimator


@dataclass
class _Source:
    index: int
    name: str
    K: np.ndarray
    T_rel: np.ndarray
    size: tuple[int, int]
    parallax: float  # full-resolution pixels over the depth range


@dataclass
class _Stage:
    """One stage's winners at its own resolution (all (H,W))."""

    q: torch.Tensor
    """Refined inverse depth."""
    score: torch.Tensor
    """Winning aggregated NCC."""
    mass: torch.Tensor
    """Soft-max probability within one step of the winner."""
    n_valid: torch.Tensor
    """Sources that see the winning hypothesis."""
    step: torch.Tensor
    """Inverse-depth step from the winner to its nearest neighbouring hypothesis."""
    info: dict = field(default_factory=dict)
    texture: torch.Tensor | None = None
    """(H,W) bool: the reference's window is textured (``min_std``), at this stage's size (the
    last stage's, at the reference's size, masks the depth map)."""


class PlaneSweepEstimator:
    """Coarse-to-fine plane sweep with windowed NCC and best-k source aggregation."""

    name = "planesweep"

    def __init__(self, conf: PlaneSweepConfig | None = None, **overrides: Any):
        conf = conf or PlaneSweepConfig()
        if overrides:
            conf = PlaneSweepConfig(**{**to_dict(conf), **overrides})
        conf.tilts_deg = tuple(float(t) for t in conf.tilts_deg)
        conf.top_k = tuple(int(k) for k in conf.top_k)
        conf.coarse_hypotheses = tuple(int(d) for d in conf.coarse_hypotheses)
        conf.refine_radii = tuple(int(r) for r in conf.refine_radii)
        conf.validate()
        self.conf = conf

    def settings(self) -> dict[str, Any]:
        conf = to_dict(self.conf)
        conf.pop("chunk_pixels")  # speed and memory only
        conf.pop("backend")
        if not conf["refine_iterations"]:  # without propagation its settings change nothing (nor the hash)
            for name in ("refine_iterations", "refine_radii", "refine_margin"):
                conf.pop(name)
        return {"estimator": self.name, "version": ALGORITHM_VERSION, **conf,
                "confidence_model": {k: v for k, v in CONFIDENCE_MODEL.items() if k != "fitted_on"}}

    def estimate(self, ref: ViewData, sources: Sequence[ViewData],
                 depth_range: tuple[float, float]) -> DepthResult:
        return self.estimate_with_features(ref, sources, depth_range)[0]

    def estimate_with_features(self, ref: ViewData, sources: Sequence[ViewData],
                               depth_range: tuple[float, float]) -> tuple[DepthResult, torch.Tensor]:
        """:meth:`estimate`, plus the (F,H,W) confidence cues (for calibration). The kernels run
        on torch's number of threads, and torch meanwhile on one (see :func:`_torch_threads`)."""
        threads = torch.get_num_threads()
        with torch.no_grad(), _torch_threads(1 if self.conf.backend == "kernels" else threads):
            return self._estimate(ref, sources, depth_range, threads)

    def _estimate(self, ref: ViewData, sources: Sequence[ViewData], depth_range: tuple[float, float],
                  threads: int) -> tuple[DepthResult, torch.Tensor]:
        t0 = time.perf_counter()
        near, far = _check_range(depth_range, ref.name)
        K_ref, T_ref = _check_camera(ref, f"reference view {ref.name!r}")
        grey_ref = _grey(ref.image, f"reference view {ref.name!r}", threads if self.conf.backend == "kernels" else 0)
        H, W = grey_ref.shape
        q_lo, q_hi = 1.0 / far, 1.0 / near

        used, skipped = self._usable_sources(sources, K_ref, T_ref, (W, H), q_lo, q_hi)
        if not used:
            why = "; ".join(f"{s['name']}: {s['reason']}" for s in skipped)
            raise EstimationError(
                f"reference view {ref.name!r}: none of its {len(sources)} source views can be used"
                + (f" ({why})" if why else ""),
                fix="check the view selection: sources must overlap the reference, with a baseline")

        stages: list[_Stage] = []
        for scale in self.conf.scales(W, H):
            ts = time.perf_counter()
            stage = self._run_stage(scale, grey_ref, K_ref, sources, used, q_lo, q_hi,
                                    stages[-1] if stages else None, threads)
            stage.info["time_s"] = round(time.perf_counter() - ts, 3)
            stages.append(stage)
        for _ in range(self.conf.refine_iterations):
            ts = time.perf_counter()
            stage = self._refine(stages[-1], grey_ref, K_ref, sources, used, q_lo, q_hi, threads)
            stage.info["time_s"] = round(time.perf_counter() - ts, 3)
            stages.append(stage)
        with _torch_threads(threads):  # no kernel runs now: torch may take every thread
            depth, conf, normal, features = self._finish(stages, grey_ref, K_ref)

        info = {
            "estimator": self.name,
            "depth_range": [near, far],
            "sources_used": [s.name for s in used],
            "sources_skipped": skipped,
            "stages": [s.info for s in stages],
            "valid_fraction": round(float((depth > 0).mean()), 4),
            "time_s": round(time.perf_counter() - t0, 3),
        }
        return DepthResult(depth=depth, confidence=conf, normal=normal, info=info), features

    # ------------------------------------------------------------------ sources

    @staticmethod
    def _usable_sources(sources: Sequence[ViewData], K_ref: np.ndarray, T_ref: np.ndarray,
                        ref_size: tuple[int, int], q_lo: float, q_hi: float
                        ) -> tuple[list[_Source], list[dict]]:
        """Sources that overlap the reference with a baseline; the others, with the reason."""
        used, skipped = [], []
        for i in range(len(sources)):
            src = sources[i]
            name = src.name or f"source {i}"
            try:
                K_s, T_s = _check_camera(src, f"source view {name!r}")
                shape = np.shape(src.image)
                if len(shape) not in (2, 3) or shape[0] < 2 or shape[1] < 2:
                    raise EstimationError(f"source view {name!r}: image of shape {shape} is not (H,W,3)")
            except EstimationError as e:
                skipped.append({"name": name, "reason": e.message})
                continue
            size = (int(shape[1]), int(shape[0]))
            T_rel = T_s @ np.linalg.inv(T_ref)
            overlap, parallax = overlap_and_parallax(K_ref, K_s, T_rel, ref_size, size, q_lo, q_hi)
            if overlap <= 0.0:
                skipped.append({"name": name, "reason": "no overlap with the reference"})
            elif parallax < 1.0:
                skipped.append({"name": name, "reason": f"no baseline (parallax {parallax:.2g} px over the range)"})
            else:
                used.append(_Source(i, name, K_s, T_rel, size, parallax))
        return used, skipped

    # ------------------------------------------------------------------ stages

    def _run_stage(self, scale: int, grey_ref: torch.Tensor, K_ref: np.ndarray,
                   sources: Sequence[ViewData], used: list[_Source], q_lo: float, q_hi: float,
                   prev: _Stage | None, threads: int) -> _Stage:
        """One stage at ``scale`` after ``prev`` (None: the first); the kernels run on ``threads``."""
        c = self.conf
        H0, W0 = grey_ref.shape
        W, H = _level_size(W0, H0, scale)
        K_l = resize_intrinsics(torch.from_numpy(K_ref), (W0, H0), (W, H))
        refw = reference_windows(_resize(grey_ref, (W, H)), c.window_radius, c.min_std)
        kthreads = threads if c.backend == "kernels" else 0  # the work between the sweeps on kernels too

        if prev is None:  # plane families over the whole range
            parallax = float(np.median(sorted(s.parallax for s in used)[:3])) / scale
            lo, hi = c.coarse_hypotheses
            Df = int(min(hi, max(lo, math.ceil(parallax / c.coarse_step_px) + 1)))
            hyp = torch.cat([tilted_plane_hypotheses(K_l, t, Df, (W, H), q_lo, q_hi, threads=kthreads)
                             for t in (0.0, *c.tilts_deg)])  # D,H,W
            k = min(c.top_k[0], len(used))
        else:
            Df = c.fine_hypotheses
            hyp = self._bands(prev, c.band, Df, c.neighbour_radius, (W, H), q_lo, q_hi, kthreads)  # D,H,W
            k = min(c.top_k[1], len(used))
        D = hyp.shape[0]
        in_range = None  # finer stages stay inside the range by construction
        if prev is None:
            lo, hi = q_lo * (1 - 1e-4), q_hi * (1 + 1e-4)
            in_range = (lo, hi) if c.backend == "kernels" else (hyp >= lo) & (hyp <= hi)  # D,H,W

        best, seen, chunk = self._sweep_sources(scale, K_l, hyp, in_range, refw, sources, used, k, threads)
        radius = c.aggregate_radius if prev is None else c.shift_radius
        mode = 0 if radius == 0 else 1 if prev is None else 2
        if c.backend == "kernels":
            stage = _winners_kernels(best, seen, hyp, D // Df, mode, radius, c.temperature, threads)
        else:
            score = best.mean(0)  # D,H,W
            del best
            stage = _winners_torch(score, seen, hyp, D // Df, mode, radius, c.temperature)
        stage.texture = refw.inv_std > 0
        stage.info = {"scale": scale, "size": [W, H], "hypotheses": D, "families": D // Df,
                      "sources": len(used), "top_k": k, "chunk": chunk}
        return stage

    def _sweep_sources(self, scale: int, K_l: torch.Tensor, hyp: torch.Tensor, in_range, refw: RefWindows,
                       sources: Sequence[ViewData], used: list[_Source], k: int, threads: int
                       ) -> tuple[torch.Tensor, torch.Tensor, int]:
        """Every used source's NCC for the hypotheses hyp (D,H,W) at ``scale`` -> (best (k,D,H,W)
        the best-k, seen (D,H,W) uint8 sources that see each hypothesis, chunk)."""
        c = self.conf
        D, H, W = hyp.shape
        kthreads = threads if c.backend == "kernels" else 0
        # np.zeros (calloc): the pages are zeroed where the sweep first touches them, on its threads
        best = torch.from_numpy(np.zeros((k, D, H, W), np.float32)) if NO_EVIDENCE == 0.0 else \
            torch.full((k, D, H, W), NO_EVIDENCE)  # k,D,H,W
        seen = torch.from_numpy(np.zeros((D, H, W), np.uint8))  # D,H,W sources that see each hypothesis
        chunk = max(1, c.chunk_pixels // (H * W))
        for s in used:
            Ws0, Hs0 = s.size
            Ws, Hs = _level_size(Ws0, Hs0, scale)
            grey_s = _resize(_grey(sources[s.index].image, f"source view {s.name!r}", kthreads), (Ws, Hs))  # Hs,Ws
            K_s = resize_intrinsics(torch.from_numpy(s.K), (Ws0, Hs0), (Ws, Hs))
            T_rel = torch.from_numpy(s.T_rel)
            if c.backend == "kernels":
                _sweep_kernels(grey_s, K_l, K_s, T_rel, hyp, in_range, refw, c.min_std, threads, best, seen)
            else:
                _sweep_torch(grey_s, K_l, K_s, T_rel, hyp, in_range, refw, c.min_std, chunk, best, seen)
        return best, seen, chunk

    def _refine(self, prev: _Stage, grey_ref: torch.Tensor, K_ref: np.ndarray, sources: Sequence[ViewData],
                used: list[_Source], q_lo: float, q_hi: float, threads: int) -> _Stage:
        """One propagation pass (``refine_iterations``) over the full-resolution stage ``prev``:
        the pixel's own surface and its neighbours' planes extrapolated to it
        (:func:`propagation_hypotheses`), scored as a finer stage scores (best-k of the sources'
        NCC, shiftable windows); where the best neighbour's plane scores ``refine_margin`` more
        than the own surface, it replaces the pixel's depth, score and sources. The soft-max mass
        and the step stay those of ``prev`` (cues of the confidence model)."""
        c = self.conf
        H, W = grey_ref.shape
        refw = reference_windows(grey_ref, c.window_radius, c.min_std)
        hyp = propagation_hypotheses(prev.q, c.refine_radii, q_lo, q_hi)  # D,H,W; 0 = own
        k = min(c.top_k[1], len(used))
        best, seen, _ = self._sweep_sources(1, torch.from_numpy(K_ref), hyp, None, refw, sources, used, k, threads)
        radius = c.shift_radius
        D = hyp.shape[0]
        if c.backend == "kernels":
            from . import planesweep_kernels as kern

            b = best.numpy()
            score = b[1] if k > 1 else np.empty((D, H, W), np.float32)
            kern.run_blocks(kern.filter_scores, D, threads, (b,), (2 if radius else 0, radius, score))
            score = torch.from_numpy(score)
        else:
            score = best.mean(0)
            if radius:
                score = F.max_pool2d(score.unsqueeze(0), 2 * radius + 1, stride=1, padding=radius)[0]
        top, idx = score[1:].max(0, keepdim=True)  # the best neighbour (the first of equals)
        take = top[0] > score[0] + c.refine_margin  # H,W
        q = torch.where(take, hyp[1:].gather(0, idx)[0], prev.q)
        s0 = torch.where(take, top[0], prev.score)
        nv = torch.where(take, seen[1:].gather(0, idx)[0].float(), prev.n_valid)
        out = _Stage(q=q, score=s0, mass=prev.mass, n_valid=nv, step=prev.step, texture=prev.texture)
        out.info = {"scale": 1, "size": [W, H], "hypotheses": D, "propagation": True, "sources": len(used),
                    "top_k": k, "taken": round(float(take.float().mean()), 4)}
        return out

    @staticmethod
    def _bands(prev: _Stage, band: float, D: int, radius: int, size: tuple[int, int], q_lo: float,
               q_hi: float, threads: int = 0) -> torch.Tensor:
        """Per-pixel inverse-depth hypotheses of a finer stage: (B*D,H,W), B bands of D, each
        ``band`` previous steps either side of a centre (shifted to stay inside the range): the
        upsampled previous estimate, and with ``radius`` > 0 the upsampled farthest and nearest
        previous estimates within ``radius`` previous-stage pixels (B = 3). With ``threads`` > 0
        the bands are written by a compiled kernel on that many threads (the same values)."""
        W, H = size

        def up(x: torch.Tensor) -> torch.Tensor:
            return F.interpolate(x[None, None], size=(H, W), mode="bilinear", align_corners=False)[0, 0]

        centres = [prev.q]  # h,w each
        if radius > 0:
            k = 2 * radius + 1
            centres += [-F.max_pool2d(-prev.q[None, None], k, 1, radius)[0, 0],  # farthest
                        F.max_pool2d(prev.q[None, None], k, 1, radius)[0, 0]]  # nearest
        half = (band * up(prev.step)).clamp(min=1e-9, max=0.5 * (q_hi - q_lo))  # H,W
        if threads > 0:
            from . import planesweep_kernels as kern

            ups = torch.stack([up(q) for q in centres]).numpy()  # B,H,W
            out = np.empty((len(centres) * D, H, W), np.float32)
            head = (ups, half.numpy(), torch.linspace(-1.0, 1.0, D).numpy(), q_lo, q_hi)
            kern.run_blocks(kern.band_planes, H, threads, head, (out,))
            return torch.from_numpy(out)
        t = torch.linspace(-1.0, 1.0, D).reshape(D, 1, 1)  # D,1,1
        out = []
        for q in centres:
            centre = torch.maximum(torch.minimum(up(q), q_hi - half), q_lo + half)  # H,W
            out.append(centre + t * half)  # D,H,W
        return torch.cat(out)  # B*D,H,W

    def _finish(self, stages: list[_Stage], grey_ref: torch.Tensor, K_ref: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, torch.Tensor]:
        """Depth, confidence, normals (numpy, reference resolution) and the (F,H,W) cues."""
        H, W = grey_ref.shape
        last, first = stages[-1], stages[0]

        def up(x: torch.Tensor) -> torch.Tensor:
            if tuple(x.shape) == (H, W):
                return x
            return F.interpolate(x[None, None].float(), size=(H, W), mode="bilinear",
                                 align_corners=False)[0, 0]

        q = up(last.q)
        disagreement = (q - up(first.q)).abs() / up(first.step).clamp(min=1e-12)
        features = confidence_features(up(last.score), up(first.score), up(first.mass),
                                       up(last.mass), disagreement, up(last.n_valid))  # F,H,W
        features = torch.nan_to_num(features, nan=0.0, posinf=0.0, neginf=0.0)
        conf = calibrated_confidence(features)

        valid = last.texture & (up(last.n_valid) >= 0.5) & (q > 0) & torch.isfinite(q)
        depth = torch.where(valid, 1.0 / q.clamp(min=1e-12), torch.zeros_like(q))
        valid &= torch.isfinite(depth) & torch.isfinite(conf)
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        conf = torch.where(valid, conf, torch.zeros_like(conf)).clamp(0, 1)
        normal = normals_from_depth(depth, torch.from_numpy(K_ref).float())
        return (depth.numpy().astype(np.float32), conf.numpy().astype(np.float32),
                normal.numpy().astype(np.float32), features)


def _sweep_torch(grey_s: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor, T_rel: torch.Tensor,
                 hyp: torch.Tensor, in_range: torch.Tensor | None, refw: RefWindows, min_std: float,
                 chunk: int, best: torch.Tensor, seen: torch.Tensor) -> None:
    """One source's NCC merged into ``best`` (k,D,H,W) and ``seen`` (D,H,W) in place: grey_s
    (Hs,Ws) the source at this stage's size, K_ref, K_src (3,3) float64 at those sizes, T_rel
    (4,4), hyp (D,H,W) inverse depths (``chunk`` at a time); where ``in_range`` (D,H,W) bool is
    given and false, no evidence."""
    D, H, W = hyp.shape
    Hs, Ws = grey_s.shape
    a, b = grid_rays(*source_rays(K_ref, K_src, T_rel, H, W), Ws, Hs)
    a, b = a.float(), b.float()  # (3,H,W), (3,)
    for j0 in range(0, D, chunk):
        j1 = min(D, j0 + chunk)
        grid, in_front = project_inverse_depths(a, b, hyp[j0:j1])  # (d,H,W,2), (d,H,W)
        valid = in_front & inside_grid(grid)  # d,H,W
        if in_range is not None:
            valid &= in_range[j0:j1]
        warped = sample_grid(grey_s.unsqueeze(0), grid)[:, 0]  # d,H,W
        del grid
        sim = ncc(refw, warped, min_std).masked_fill_(~valid, NO_EVIDENCE)  # d,H,W
        insert_best_k(best[:, j0:j1], sim)
        seen[j0:j1] += valid


def _sweep_kernels(grey_s: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor, T_rel: torch.Tensor,
                   hyp: torch.Tensor, in_range: tuple[float, float] | None, refw: RefWindows, min_std: float,
                   threads: int, best: torch.Tensor, seen: torch.Tensor) -> None:
    """:func:`_sweep_torch` by the compiled kernel on ``threads`` threads; ``in_range`` is
    (lo, hi) (hypotheses outside carry no evidence) or None."""
    from . import planesweep_kernels as kern

    M = (K_src @ T_rel[:3, :3] @ torch.linalg.inv(K_ref)).numpy()  # 3,3
    bv = (K_src @ T_rel[:3, 3]).numpy()  # 3
    lo, hi = (np.float32(v) for v in (in_range or (0.0, 0.0)))  # compared in float32, as torch does
    D, H, _ = hyp.shape
    args = (grey_s.contiguous().numpy(), M, bv, hyp.contiguous().numpy())
    tail = (refw.image.contiguous().numpy(), refw.mean.contiguous().numpy(), refw.inv_std.contiguous().numpy(),
            refw.radius, min_std, lo, hi, in_range is not None, NO_EVIDENCE, best.numpy(), seen.numpy())
    kern.run_tasks(kern.sweep_source, [args + blk + tail for blk in kern.split_work(D, H, threads, refw.radius)],
                   threads)


def _winners_torch(score: torch.Tensor, seen: torch.Tensor, hyp: torch.Tensor, families: int, mode: int,
                   radius: int, temperature: float) -> _Stage:
    """A stage's result from its sweep: score (D,H,W) the mean of the best-k, seen (D,H,W),
    hyp (D,H,W) of ``families`` plane families of D / families hypotheses each. With mode 1 the
    score is box-filtered over windows of ``radius`` (the first stage), with mode 2 it is the
    maximum there (shiftable windows, finer stages), with mode 0 taken as it is; then
    :func:`_winner` per family, and per pixel the family that scores best."""
    if mode == 1:
        score = box_mean(score, radius)  # D,H,W
    elif mode == 2:
        score = F.max_pool2d(score.unsqueeze(0), 2 * radius + 1, stride=1, padding=radius)[0]  # D,H,W
    Df = hyp.shape[0] // families
    stages = [_winner(score[i:i + Df], seen[i:i + Df], hyp[i:i + Df], temperature) for i in range(0, hyp.shape[0], Df)]
    return stages[0] if len(stages) == 1 else _pick_family(stages)


def _winners_kernels(best: torch.Tensor, seen: torch.Tensor, hyp: torch.Tensor, families: int, mode: int,
                     radius: int, temperature: float, threads: int) -> _Stage:
    """:func:`_winners_torch` of ``best.mean(0)`` by the compiled kernels on ``threads`` threads,
    from best (k,D,H,W) itself (overwritten: the mean, then the filtered score, go into it)."""
    from . import planesweep_kernels as kern

    k, D, H, W = best.shape
    b = best.numpy()
    score = b[1] if k > 1 else np.empty((D, H, W), np.float32)  # D,H,W
    kern.run_blocks(kern.filter_scores, D, threads, (b,), (mode, radius, score))
    out = [np.empty((H, W), np.float32) for _ in range(5)]  # q, score, mass, n_valid, step
    kern.run_blocks(kern.pick_winners, H, threads, (score, seen.numpy(), hyp.numpy(), families, temperature),
                    tuple(out))
    q, s0, mass, nv, step = (torch.from_numpy(a) for a in out)
    return _Stage(q=q, score=s0, mass=mass, n_valid=nv, step=step)


def _winner(score: torch.Tensor, n_valid: torch.Tensor, hyp: torch.Tensor, temperature: float) -> _Stage:
    """Winner-take-all with parabola refinement: score (D,H,W), n_valid (D,H,W), hyp (D,H,W)
    inverse depths with a per-pixel uniform step -> a _Stage (soft-max mass at ``temperature``)."""
    D = score.shape[0]
    idx = score.argmax(0, keepdim=True)  # 1,H,W
    im, ip = (idx - 1).clamp(min=0), (idx + 1).clamp(max=D - 1)  # 1,H,W
    s0, sm, sp = score.gather(0, idx)[0], score.gather(0, im)[0], score.gather(0, ip)[0]  # H,W
    q0 = hyp.gather(0, idx)[0]  # H,W
    step = (hyp[1] - hyp[0]).abs() if D > 1 else torch.zeros_like(q0)  # H,W
    has_m, has_p = idx[0] > 0, idx[0] < D - 1  # H,W
    curv = sm - 2.0 * s0 + sp  # H,W, < 0 at a strict maximum
    inner = has_m & has_p & (curv < -1e-6)
    offset = torch.where(inner, 0.5 * (sm - sp) / curv.clamp(max=-1e-6), torch.zeros_like(s0))
    q = q0 + offset.clamp(-0.5, 0.5) * step  # H,W

    prob = torch.softmax(score / temperature, dim=0)  # D,H,W
    mass = prob.gather(0, idx)[0]
    mass = mass + torch.where(has_m, prob.gather(0, im)[0], torch.zeros_like(mass))
    mass = mass + torch.where(has_p, prob.gather(0, ip)[0], torch.zeros_like(mass))
    nv = n_valid.gather(0, idx)[0].float()  # H,W
    return _Stage(q=q, score=s0, mass=mass.clamp(0, 1), n_valid=nv, step=step)


@contextlib.contextmanager
def _torch_threads(n: int):
    """Context: torch on ``n`` threads, restored on exit. The kernels run on threads of their
    own; torch's few small operations between them run on one, so that its OpenMP workers are
    not woken, and do not spin afterwards beside the kernels' threads (they do unless
    ``OMP_WAIT_POLICY=PASSIVE``: on two cores a view took twice as long)."""
    before = torch.get_num_threads()
    if n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if n != before:
            torch.set_num_threads(before)


def _pick_family(families: list[_Stage]) -> _Stage:
    """Per pixel, the plane family whose winner scores best."""
    pick = torch.stack([f.score for f in families]).argmax(0, keepdim=True)  # 1,H,W

    def sel(name: str) -> torch.Tensor:
        return torch.stack([getattr(f, name) for f in families]).gather(0, pick)[0]  # H,W

    return _Stage(q=sel("q"), score=sel("score"), mass=sel("mass"), n_valid=sel("n_valid"), step=sel("step"))
