"""A weights-free multi-view plane-sweep depth estimator (torch, CPU).

How it works, coarse to fine (default scales 4x, 2x, 1x):

1. **Hypotheses.** At the coarsest scale, fronto-parallel planes uniform in inverse depth over
   the view's ``(near, far)`` range. At each finer scale, per-pixel hypotheses in a narrow band
   (``band`` times the previous scale's spacing either side) around the upsampled estimate,
   like the cascade of the MVSFormer network.
2. **Photo-consistency.** For each source (accessed one at a time) and each chunk of
   hypotheses, the source's grey image is warped into the reference with ``grid_sample``
   (:mod:`mvsrecon.geometry.warp`) and compared with the reference by zero-mean NCC over a
   small window, computed with box filters (:mod:`mvsrecon.depth.ncc`).
3. **Occlusion-robust aggregation.** Per pixel and hypothesis, a running best-``top_k`` of the
   sources' NCC is kept; the score is their mean, so a source that is occluded or out of view
   at a pixel does not spoil the match there.
4. **Winner-take-all** over the hypotheses, refined to sub-hypothesis precision by a parabola
   through the winner's and its neighbours' scores.
5. **Confidence** (see :func:`calibrated_confidence`): a logistic model of the probability
   that the depth is within 1 % of the truth, fitted on rendered scenes with exact ground
   truth, from three cues: the winning score, the soft-max probability mass around the winner
   at the coarsest scale (is the match unique over the whole range?) and the agreement of the
   fine estimate with the coarse one.
6. **Normals** from the depth map (:func:`mvsrecon.geometry.normals.normals_from_depth`).

Memory is bounded: the cost of one scale is held as ``top_k`` x hypotheses x pixels float32,
and temporaries are processed in chunks of hypotheses sized by ``chunk_mb``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..config import to_dict
from ..errors import EstimationError
from ..geometry.normals import normals_from_depth
from ..geometry.warp import (inside_image, project_inverse_depths, resize_intrinsics, source_rays,
                             warp_image)
from .base import DepthResult, ViewData
from .ncc import RefWindows, insert_best_k, ncc, reference_windows

ALGORITHM_VERSION = 1
"""Bumped whenever a change alters the output for the same settings (hashed into settings())."""

INVALID_SCORE = -1.0
"""Score of a (pixel, hypothesis, source) whose sample falls outside the source or behind it."""


@dataclass
class PlaneSweepConfig:
    """Settings of the plane-sweep estimator (all of them change the output)."""

    scales: tuple[int, ...] = (4, 2, 1)
    """Downsampling factor of each stage, coarsest first (the last should be 1)."""
    hypotheses: tuple[int, ...] = (96, 16, 8)
    """Depth hypotheses per stage (the first: planes over the whole range)."""
    band: tuple[float, ...] = (3.0, 3.0)
    """Half-width of each finer stage's search band, in hypothesis spacings of the stage before."""
    window_radius: tuple[int, ...] = (3, 3, 3)
    """NCC window radius per stage (window side 2r+1)."""
    top_k: int = 3
    """How many of the best-matching sources are averaged per pixel and hypothesis."""
    min_std: float = 0.01
    """Windows with a grey standard deviation below this (grey in [0,1]) carry no evidence."""
    temperature: float = 0.05
    """Soft-max temperature over NCC scores for the probability-mass confidence cue."""
    edge_bands: bool = True
    """Near depth edges, split a finer stage's hypotheses between two bands (both surfaces)."""
    chunk_mb: int = 512
    """Working memory for one chunk of hypotheses (the peak is a few times this)."""

    def validate(self) -> None:
        from ..errors import InputError

        n = len(self.scales)
        if n == 0 or len(self.hypotheses) != n or len(self.window_radius) != n or len(self.band) != n - 1:
            raise InputError(
                "plane-sweep settings disagree: scales, hypotheses and window_radius need one entry "
                "per stage and band one entry per stage after the first",
                fix=f"got scales={self.scales}, hypotheses={self.hypotheses}, "
                    f"window_radius={self.window_radius}, band={self.band}")
        if any(s < 1 for s in self.scales) or any(d < 2 for d in self.hypotheses) or self.top_k < 1:
            raise InputError("plane-sweep settings out of range",
                             fix="scales >= 1, hypotheses >= 2 per stage, top_k >= 1")


# --------------------------------------------------------------------------- confidence

CONFIDENCE_MODEL = {
    "target": "relative depth error < 1%",
    "bias": -6.0,
    "score": 8.0,
    "coarse_mass": 3.0,
    "disagreement": -1.0,
}
"""Logistic-regression weights of :func:`calibrated_confidence` (fitted by
``bench/depth_planesweep.py --calibrate`` on rendered scenes; see there)."""


def calibrated_confidence(score: torch.Tensor, coarse_mass: torch.Tensor,
                          disagreement: torch.Tensor) -> torch.Tensor:
    """P(relative depth error < 1 %) under a logistic model of three cues.

    score (H,W) winning mean best-k NCC in [-1,1]; coarse_mass (H,W) soft-max probability
    within one hypothesis of the winner at the coarsest stage, in [0,1]; disagreement (H,W)
    distance of the final inverse depth from the upsampled coarse one, in coarse hypothesis
    spacings -> (H,W) confidence in [0,1].

    The target is the same question MVSFormer's confidence answers (how sure is the network
    that the depth lies in its winning hypothesis bin, whose width at its last stage is about
    1 % of the depth), so ``--conf 0.5`` keeps, for either estimator, the pixels that are more
    likely than not within about 1 % of the truth.
    """
    m = CONFIDENCE_MODEL
    z = (m["bias"] + m["score"] * score + m["coarse_mass"] * coarse_mass
         + m["disagreement"] * disagreement)
    return torch.sigmoid(z)


# --------------------------------------------------------------------------- images


def _grey(image: np.ndarray, what: str) -> torch.Tensor:
    """(H,W,3) / (H,W,1) / (H,W) image -> (H,W) float32 grey in [-0.5, 0.5]."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = a[..., :3]
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    elif a.ndim != 2:
        raise EstimationError(f"{what}: image of shape {a.shape} is not (H,W,3) RGB",
                              fix="pass RGB uint8 images")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise EstimationError(f"{what}: image of shape {a.shape} is too small")
    if a.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif a.dtype == np.uint16:
        scale = 1.0 / 65535.0
    elif np.issubdtype(a.dtype, np.floating):
        scale = 1.0 if np.nanmax(a) <= 1.5 else 1.0 / 255.0
    else:
        raise EstimationError(f"{what}: image dtype {a.dtype} is not supported", fix="pass uint8 RGB")
    t = torch.from_numpy(np.ascontiguousarray(a)).to(torch.float32)
    if t.dim() == 3:
        t = t @ torch.tensor([0.299, 0.587, 0.114])  # H,W
    t = torch.nan_to_num(t * scale, nan=0.0, posinf=1.0, neginf=0.0)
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


# --------------------------------------------------------------------------- the estimator


@dataclass
class _Source:
    index: int
    name: str
    K: np.ndarray
    T_rel: np.ndarray
    size: tuple[int, int]


@dataclass
class _Stage:
    """One stage's result at its own resolution."""

    q: torch.Tensor  # H,W refined inverse depth
    score: torch.Tensor  # H,W winning score
    mass: torch.Tensor  # H,W soft-max mass around the winner
    n_valid: torch.Tensor  # H,W sources that saw the winner
    step: torch.Tensor  # H,W inverse-depth step between the winner and its nearest neighbour
    info: dict = field(default_factory=dict)


class PlaneSweepEstimator:
    """Coarse-to-fine plane sweep with windowed NCC and best-k source aggregation."""

    name = "planesweep"

    def __init__(self, conf: PlaneSweepConfig | None = None, **overrides: Any):
        conf = conf or PlaneSweepConfig()
        if overrides:
            conf = PlaneSweepConfig(**{**to_dict(conf), **overrides})
        conf.scales = tuple(conf.scales)
        conf.hypotheses = tuple(conf.hypotheses)
        conf.band = tuple(conf.band)
        conf.window_radius = tuple(conf.window_radius)
        conf.validate()
        self.conf = conf

    def settings(self) -> dict[str, Any]:
        return {"estimator": self.name, "version": ALGORITHM_VERSION, **to_dict(self.conf),
                "confidence_model": dict(CONFIDENCE_MODEL)}

    # ------------------------------------------------------------------ public

    def estimate(self, ref: ViewData, sources: Sequence[ViewData],
                 depth_range: tuple[float, float]) -> DepthResult:
        t0 = time.perf_counter()
        near, far = self._check_range(depth_range, ref.name)
        K_ref, T_ref = _check_camera(ref, f"reference view {ref.name!r}")
        grey_ref = _grey(ref.image, f"reference view {ref.name!r}")
        H, W = grey_ref.shape
        q_lo, q_hi = 1.0 / far, 1.0 / near

        used, skipped = self._select_sources(sources, K_ref, T_ref, (W, H), q_lo, q_hi)
        if not used:
            raise EstimationError(
                f"reference view {ref.name!r}: none of its {len(sources)} source views can be used"
                + (f" ({'; '.join(s['name'] + ': ' + s['reason'] for s in skipped)})" if skipped else ""),
                fix="check the view selection (source views must overlap the reference with a baseline)")

        with torch.no_grad():
            stages: list[_Stage] = []
            for si, scale in enumerate(self.conf.scales):
                ts = time.perf_counter()
                stage = self._run_stage(si, grey_ref, K_ref, sources, used, q_lo, q_hi,
                                        stages[-1] if stages else None)
                stage.info["time_s"] = round(time.perf_counter() - ts, 3)
                stages.append(stage)
            depth, conf, normal = self._finish(stages, grey_ref, K_ref)

        info = {
            "estimator": self.name,
            "depth_range": [near, far],
            "sources_used": [s.name for s in used],
            "sources_skipped": skipped,
            "stages": [s.info for s in stages],
            "valid_fraction": float((depth > 0).mean()),
            "time_s": round(time.perf_counter() - t0, 3),
        }
        return DepthResult(depth=depth, confidence=conf, normal=normal, info=info)

    # ------------------------------------------------------------------ checks

    @staticmethod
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

    def _select_sources(self, sources: Sequence[ViewData], K_ref: np.ndarray, T_ref: np.ndarray,
                        ref_size: tuple[int, int], q_lo: float, q_hi: float
                        ) -> tuple[list[_Source], list[dict]]:
        """Sources that overlap the reference and have a baseline; the rest, with the reason."""
        used, skipped = [], []
        W, H = ref_size
        for i in range(len(sources)):
            src = sources[i]
            name = src.name or f"source {i}"
            try:
                K_s, T_s = _check_camera(src, f"source view {name!r}")
                grey = _grey(src.image, f"source view {name!r}")
            except EstimationError as e:
                skipped.append({"name": name, "reason": e.message})
                continue
            Hs, Ws = grey.shape
            T_rel = T_s @ np.linalg.inv(T_ref)
            overlap, parallax = _overlap_and_parallax(K_ref, K_s, T_rel, (W, H), (Ws, Hs), q_lo, q_hi)
            if overlap <= 0.0:
                skipped.append({"name": name, "reason": "no overlap with the reference"})
            elif parallax < 1.0:
                skipped.append({"name": name, "reason": f"no baseline (parallax {parallax:.2g} px over the depth range)"})
            else:
                used.append(_Source(i, name, K_s, T_rel, (Ws, Hs)))
        return used, skipped

    # ------------------------------------------------------------------ stages

    def _run_stage(self, si: int, grey_ref: torch.Tensor, K_ref: np.ndarray,
                   sources: Sequence[ViewData], used: list[_Source], q_lo: float, q_hi: float,
                   prev: _Stage | None) -> _Stage:
        c = self.conf
        scale, D, r = c.scales[si], c.hypotheses[si], c.window_radius[si]
        H0, W0 = grey_ref.shape
        W, H = _level_size(W0, H0, scale)
        K_l = resize_intrinsics(torch.from_numpy(K_ref), (W0, H0), (W, H))
        refw = reference_windows(_resize(grey_ref, (W, H)), r, c.min_std)

        if prev is None:  # planes over the whole range
            hyp = torch.linspace(q_lo, q_hi, D).reshape(D, 1, 1).expand(D, H, W)  # D,H,W
        else:
            hyp = self._band_hypotheses(prev, c.band[si - 1], c.window_radius[si - 1], D, (W, H),
                                        q_lo, q_hi, c.edge_bands)  # D,H,W

        k = min(c.top_k, len(used))
        best = torch.full((k, D, H, W), INVALID_SCORE)  # k,D,H,W
        per_hyp_bytes = 4 * 18 * H * W
        chunk = max(1, int(c.chunk_mb * 2**20 // per_hyp_bytes))
        for s in used:
            src = sources[s.index]
            Ws0, Hs0 = s.size
            Ws, Hs = _level_size(Ws0, Hs0, scale)
            grey_s = _resize(_grey(src.image, s.name), (Ws, Hs))  # Hs,Ws
            del src
            K_s = resize_intrinsics(torch.from_numpy(s.K), (Ws0, Hs0), (Ws, Hs))
            a, b = source_rays(K_l, K_s, torch.from_numpy(s.T_rel), H, W)
            a, b = a.float(), b.float()  # (3,H,W), (3,)
            for j0 in range(0, D, chunk):
                j1 = min(D, j0 + chunk)
                xy, in_front = project_inverse_depths(a, b, hyp[j0:j1])  # (d,H,W,2), (d,H,W)
                valid = in_front & inside_image(xy, Ws, Hs)  # d,H,W
                warped = warp_image(grey_s.unsqueeze(0), xy)[:, 0]  # d,H,W
                del xy
                sim = ncc(refw, warped, c.min_std)  # d,H,W
                sim.masked_fill_(~valid, INVALID_SCORE)
                insert_best_k(best[:, j0:j1], sim)

        n_valid = (best > INVALID_SCORE).sum(0, dtype=torch.int16)  # D,H,W
        score = best.mean(0)  # D,H,W
        del best
        stage = self._winner(score, n_valid, hyp)
        stage.info = {"scale": scale, "size": [W, H], "hypotheses": D, "window": 2 * r + 1,
                      "median_step": float(stage.step.median()), "chunk": chunk}
        return stage

    @staticmethod
    def _band_hypotheses(prev: _Stage, band: float, radius: int, D: int, size: tuple[int, int],
                         q_lo: float, q_hi: float, edge_bands: bool = True) -> torch.Tensor:
        """Per-pixel inverse-depth hypotheses of a finer stage: (D,H,W), ascending.

        The band spans ``band`` previous steps either side of the upsampled estimate. Near a
        depth edge the previous stage's window straddled both surfaces, so its estimate may
        belong to either: where an estimate within the previous window lies outside the band,
        half of the hypotheses go to a second band of the same width around that estimate
        (the one farthest from this pixel's), and this stage picks between them. Both bands keep
        the step of the single band (each spans half its width).
        """
        W, H = size

        def up(x: torch.Tensor) -> torch.Tensor:
            return F.interpolate(x[None, None], size=(H, W), mode="bilinear", align_corners=False)[0, 0]

        k = 2 * radius + 1
        q_max = up(F.max_pool2d(prev.q[None, None], k, stride=1, padding=radius)[0, 0])  # H,W
        q_min = up(-F.max_pool2d(-prev.q[None, None], k, stride=1, padding=radius)[0, 0])  # H,W
        q = up(prev.q)  # H,W
        half = band * up(prev.step)  # H,W
        other = torch.where(q - q_min > q_max - q, q_min, q_max)  # H,W
        split = (other - q).abs() > 2 * half  # H,W: a second surface outside the band
        if not edge_bands:
            split.zero_()

        step = 2 * half / (D - 1)  # H,W

        def spread(centre: torch.Tensor, n: int) -> torch.Tensor:  # -> n,H,W
            h = torch.minimum(0.5 * (n - 1) * step, torch.full_like(step, 0.5 * (q_hi - q_lo)))
            c = torch.maximum(torch.minimum(centre, q_hi - h), q_lo + h)
            t = torch.arange(n, dtype=step.dtype).reshape(n, 1, 1) - 0.5 * (n - 1)
            return c + t * step

        single = spread(q, D)  # D,H,W
        n1 = D // 2
        double = torch.cat([spread(q, n1), spread(other, D - n1)])  # D,H,W
        hyp = torch.where(split.unsqueeze(0), double, single)
        return hyp.sort(dim=0).values

    def _winner(self, score: torch.Tensor, n_valid: torch.Tensor, hyp: torch.Tensor) -> _Stage:
        """Winner-take-all with parabola refinement: score (D,H,W), hyp (D,H,W) -> a _Stage."""
        D = score.shape[0]
        idx = score.argmax(0, keepdim=True)  # 1,H,W
        im, ip = (idx - 1).clamp(min=0), (idx + 1).clamp(max=D - 1)  # 1,H,W
        s0, sm, sp = score.gather(0, idx)[0], score.gather(0, im)[0], score.gather(0, ip)[0]  # H,W
        q0, qm, qp = hyp.gather(0, idx)[0], hyp.gather(0, im)[0], hyp.gather(0, ip)[0]  # H,W
        dm, dp = q0 - qm, qp - q0  # H,W steps to the neighbours (0 at the ends)
        has_m, has_p = idx[0] > 0, idx[0] < D - 1
        big = torch.full_like(dm, float("inf"))
        step = torch.minimum(torch.where(has_m, dm, big), torch.where(has_p, dp, big))  # H,W
        step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
        # a parabola through three equally spaced scores; skipped at the ends and between bands
        curv = sm - 2.0 * s0 + sp  # H,W, < 0 at a strict maximum
        even = (dm - dp).abs() <= 0.05 * torch.maximum(dm, dp)
        inner = has_m & has_p & even & (curv < -1e-6)
        offset = torch.where(inner, 0.5 * (sm - sp) / curv.clamp(max=-1e-6), torch.zeros_like(s0))
        q = q0 + offset.clamp(-0.5, 0.5) * step  # H,W

        prob = torch.softmax(score / self.conf.temperature, dim=0)  # D,H,W
        mass = prob.gather(0, idx)[0]
        mass = mass + torch.where(has_m, prob.gather(0, im)[0], torch.zeros_like(mass))
        mass = mass + torch.where(has_p, prob.gather(0, ip)[0], torch.zeros_like(mass))
        nv = n_valid.gather(0, idx)[0]  # H,W
        return _Stage(q=q, score=s0, mass=mass.clamp(0, 1), n_valid=nv, step=step)

    def _finish(self, stages: list[_Stage], grey_ref: torch.Tensor, K_ref: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth, confidence and normals at the reference's resolution."""
        H, W = grey_ref.shape
        last, first = stages[-1], stages[0]

        def up(x: torch.Tensor) -> torch.Tensor:
            if tuple(x.shape) == (H, W):
                return x
            return F.interpolate(x[None, None].float(), size=(H, W), mode="bilinear",
                                 align_corners=False)[0, 0]

        q = up(last.q)
        score = up(last.score)
        coarse_mass = up(first.mass)
        disagreement = (q - up(first.q)).abs() / up(first.step).clamp(min=1e-12)
        conf = calibrated_confidence(score, coarse_mass, disagreement)

        r = self.conf.window_radius[-1]
        texture = reference_windows(grey_ref, r, self.conf.min_std).inv_std > 0
        valid = texture & (up(last.n_valid) >= 0.5) & (q > 0) & torch.isfinite(q) & torch.isfinite(conf)
        depth = torch.where(valid, 1.0 / q.clamp(min=1e-12), torch.zeros_like(q))
        valid &= torch.isfinite(depth)
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        conf = torch.where(valid, conf, torch.zeros_like(conf)).clamp(0, 1)
        normal = normals_from_depth(depth, torch.from_numpy(K_ref).float())
        return (depth.numpy().astype(np.float32), conf.numpy().astype(np.float32),
                normal.numpy().astype(np.float32))


def _overlap_and_parallax(K_ref: np.ndarray, K_src: np.ndarray, T_rel: np.ndarray,
                          ref_size: tuple[int, int], src_size: tuple[int, int],
                          q_lo: float, q_hi: float, n: int = 24, m: int = 9) -> tuple[float, float]:
    """Fraction of sampled (pixel, depth) pairs of the reference frustum that land inside the
    source, and the largest shift (pixels) of a sampled pixel's projection over the range."""
    W, H = ref_size
    Ws, Hs = src_size
    K_r = torch.from_numpy(K_ref)
    a, b = source_rays(K_r, torch.from_numpy(K_src), torch.from_numpy(T_rel), H, W)
    ys = torch.linspace(0, H - 1, n).round().long()
    xs = torch.linspace(0, W - 1, n).round().long()
    a = a[:, ys][:, :, xs]  # 3,n,n
    q = torch.linspace(q_lo, q_hi, m, dtype=a.dtype).reshape(m, 1, 1)  # m,1,1
    xy, front = project_inverse_depths(a, b, q, eps=1e-9)  # (m,n,n,2), (m,n,n)
    inside = front & inside_image(xy, Ws, Hs)
    overlap = float(inside.double().mean())
    if not inside.any():
        return overlap, 0.0
    both = front[0] & front[-1]
    shift = (xy[-1] - xy[0]).norm(dim=-1)
    parallax = float(shift[both].max()) if both.any() else float("inf")
    return overlap, parallax
