"""MVSFormer (Cao, Ren, Fu, TMLR 2022): cascade multi-view stereo with ViT-enhanced FPN features.

Two variants, one row each in ``variants.VARIANTS``:

* ``mvsformer`` (official "twins", ``TwinMVSNet``): FPN + trainable Twins-SVT-small;
* ``mvsformer-p`` (official "dino", ``DINOMVSNet``): FPN + frozen DINO ViT-S/16 whose
  patch features are gated by its [CLS] attention.

Four cascade stages with 32, 16, 8, 4 hypotheses sampled in inverse depth on grids of
1/8, 1/4, 1/2 and 1 of the image. Stage 1 covers the whole range; every later stage
re-centres on the previous estimate (``hypotheses.py``). Per stage: group-wise correlation
of the reference with each warped source, visibility weights from the entropy of each
source's correlation, the weighted mean over sources, a 3D U-Net, and depth by a
temperature soft-argmax.

Two entry points run the same cascade:

* ``model(imgs, proj_matrices, depth_values, tmp)``: the official call signature and output
  dict (``out["stage1"]["depth"]``, ``out["refined_depth"]``, ``out["photometric_confidence"]``);
  in training mode it is the official training cascade (what ``mvsrecon.train`` runs);
* ``model.infer(ref_image, ref_proj, sources, depth_min, depth_max)``: streams the sources
  (a sequence indexed lazily), so memory does not grow with their number.

Any H x W works: images are padded right/bottom (replicating the edge, which leaves K
unchanged) to a multiple of ``PAD_MULTIPLE`` = 64 and the outputs are cropped back.
Why 64: the FPN needs H/8 integral, the stage-1 U-Net halves the 1/8 grid three more times
(H/64), the Twins pyramid reaches 1/32 of the half-resolution ViT input (H/64), and the
DINO patch grid is 1/16 of it (H/32). The official code needs the same divisibility, so
inputs that it accepts are not padded and agree with it.
"""
from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import EstimationError, InputError
from .backbone import FeatureNet
from .cost_volume import CostAccumulator, VisibilityNet
from .depth_head import photometric_confidence, regress_depth, similarity_depth, upsample_nearest
from .hypotheses import initial_inverse_hypotheses, refined_inverse_hypotheses
from .regularization import CostUNet3D
from .sources import POLICIES, SourceFeatureStore
from .variants import Variant, get_variant

PAD_MULTIPLE = 64
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class CascadeStage(nn.Module):
    """One cascade stage's learned parts: the visibility CNN and the cost-volume U-Net.

    In eval mode depth is the temperature soft-argmax; in training mode, as in the official
    code, it is the hypothesis of the largest logit (the loss uses the logits).
    """

    def __init__(self, groups: int, num_hypotheses: int):
        super().__init__()
        self.visibility = VisibilityNet()
        self.regularizer = CostUNet3D(groups, groups, strided_depth=num_hypotheses > 8)

    def forward(self, volume: torch.Tensor, hypotheses: torch.Tensor, temperature: float) -> dict[str, torch.Tensor]:
        logits = self.regularizer(volume).float()  # B,G,D,H,W -> B,D,H,W
        with torch.autocast(logits.device.type, enabled=False):  # softmax over D and regression in fp32
            probability = F.softmax(logits, dim=1)  # B,D,H,W
            if self.training:
                index = logits.detach().argmax(dim=1, keepdim=True)  # B,1,H,W
                depth = torch.gather(hypotheses, 1, index).squeeze(1)  # B,H,W
            else:
                depth = regress_depth(logits, hypotheses, temperature)  # B,H,W
        return {
            "depth": depth,  # B,H,W
            "prob_volume": probability,  # B,D,H,W
            "photometric_confidence": photometric_confidence(probability).detach(),  # B,H,W
            "depth_values": hypotheses,  # B,D,H,W
            "prob_volume_pre": logits,  # B,D,H,W
        }


def pad_image(image: torch.Tensor, multiple: int = PAD_MULTIPLE) -> torch.Tensor:
    """Pad (B,3,H,W) right/bottom by edge replication to multiples of ``multiple``."""
    H, W = image.shape[-2:]
    ph, pw = (-H) % multiple, (-W) % multiple
    if ph == 0 and pw == 0:
        return image
    return F.pad(image, (0, pw, 0, ph), mode="replicate")  # B,3,Hp,Wp


def normalize_image(image: np.ndarray | torch.Tensor, device=None) -> torch.Tensor:
    """(H,W,3) uint8 RGB -> (1,3,H,W) float32 ``(x/255 - mean) / std`` with the ImageNet statistics."""
    if isinstance(image, np.ndarray) and not (image.flags.writeable and image.flags.c_contiguous):
        image = np.array(image, copy=True)  # torch refuses read-only arrays (e.g. memory-mapped images)
    t = torch.as_tensor(image, device=device).permute(2, 0, 1).float() / 255.0  # 3,H,W
    mean, std = _imagenet_stats(t.device)  # 3,1,1 ; 3,1,1
    return ((t - mean) / std).unsqueeze(0)  # 1,3,H,W


@functools.lru_cache(maxsize=None)
def _imagenet_stats(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, std) as (3,1,1) float32 on ``device``, made once per device: on a GPU a copy from the
    host waits for the queued work, so one per image would stall the stream."""
    with torch.inference_mode(False):  # plain tensors, usable outside inference mode too
        return (torch.tensor(IMAGENET_MEAN, device=device).view(3, 1, 1),
                torch.tensor(IMAGENET_STD, device=device).view(3, 1, 1))


def make_proj(K: np.ndarray | torch.Tensor, T: np.ndarray | torch.Tensor, device=None) -> torch.Tensor:
    """K (3,3) at image resolution and world-to-camera T (4,4) -> (1,2,4,4) official projection pair."""
    proj = torch.zeros(1, 2, 4, 4, dtype=torch.float32, device=device)
    proj[0, 0] = torch.as_tensor(np.asarray(T, dtype=np.float32), device=device)
    proj[0, 1, :3, :3] = torch.as_tensor(np.asarray(K, dtype=np.float32), device=device)
    return proj


def stage_proj(proj: torch.Tensor, stage: int, num_stages: int = 4) -> torch.Tensor:
    """Image-resolution (B,2,4,4) -> the stage's: K rows 0-1 times 2^(stage - num_stages), as the official loader."""
    scale = 2.0 ** (stage - num_stages)
    if scale == 1.0:
        return proj
    out = proj.clone()
    out[:, 1, :2, :] = proj[:, 1, :2, :] * scale
    return out


class _Views:
    """The cascade's view access: ``image(i)`` (B,3,H,W) and ``proj(i, stage)`` (B,2,4,4); i = 0 is the reference.

    ``batch`` (B*V,3,H,W), when given, holds every view at once for the training-mode features.
    """

    def __init__(self, count: int, image: Callable[[int], torch.Tensor],
                 proj: Callable[[int, int], torch.Tensor], batch: torch.Tensor | None = None):
        self.count, self.image, self.proj, self.batch = count, image, proj, batch


@dataclass
class DebugRecord:
    """Intermediate tensors of one forward, by name, in the order they were produced."""

    tensors: dict[str, list[torch.Tensor]] = field(default_factory=dict)

    def __call__(self, name: str, tensor: torch.Tensor) -> None:
        self.tensors.setdefault(name, []).append(tensor.detach())


def _temperatures(tmp: float | Sequence[float], n: int) -> list[float]:
    if isinstance(tmp, (int, float)):
        return [float(tmp)] * n
    tmp = [float(t) for t in tmp]
    if len(tmp) != n:
        raise InputError(f"expected {n} per-stage temperatures, got {len(tmp)}")
    return tmp


class MVSFormer(nn.Module):
    """The MVSFormer network; ``build_mvsformer(variant)`` makes one."""

    def __init__(self, config: Variant):
        super().__init__()
        self.config = config
        self.features = FeatureNet(config.vit, config.feature_channels, config.vit_scale, config.freeze_vit)
        if config.freeze_vit:
            getattr(self.features, config.vit).requires_grad_(False)
        self.stages = nn.ModuleList(CascadeStage(config.groups, d) for d in config.num_hypotheses)

    # ------------------------------------------------------------------ official call
    def forward(self, imgs: torch.Tensor, proj_matrices: dict[str, torch.Tensor], depth_values: torch.Tensor,
                tmp: float | Sequence[float] = 2.0, *, debug: DebugRecord | None = None,
                autocast_dtype: torch.dtype | None = None) -> dict[str, Any]:
        """Official signature: imgs (B,V,3,H,W) normalised, view 0 the reference; proj_matrices
        {"stage1".."stage4": (B,V,2,4,4)} with K scaled to each stage's grid; depth_values (B,N)
        of which only the first (dmin) and last (dmax) are used.

        Returns the official dict: ``out["stage{s}"]`` with depth (B,h,w), prob_volume,
        prob_volume_pre, depth_values (B,D,h,w), photometric_confidence (B,H,W, nearest-upsampled),
        sim_depth (B,h,w, eval mode only); the top level holds stage 4's entries plus
        ``refined_depth`` and ``photometric_confidence`` (the mean of the four stage confidences).

        In training mode this is the official training cascade: the feature network sees the
        B*V images as one batch (its BatchNorm statistics cover every view), H and W must be
        multiples of ``PAD_MULTIPLE``, and the loss reads ``prob_volume_pre`` / ``depth_values``.
        """
        if imgs.dim() != 5 or imgs.shape[1] < 2:
            raise InputError(f"imgs must be (B,V,3,H,W) with V >= 2, got {tuple(imgs.shape)}")
        B, V, _, H, W = imgs.shape
        batch = None
        if self.training:
            if H % PAD_MULTIPLE or W % PAD_MULTIPLE:
                raise InputError(f"training images must be multiples of {PAD_MULTIPLE} in both sides, got {H}x{W}",
                                 fix=f"use crop sizes that are multiples of {PAD_MULTIPLE} (see the sampler's sizes)")
            batch = imgs.reshape(B * V, 3, H, W)  # B*V,3,H,W
        views = _Views(V, lambda i: imgs[:, i], lambda i, s: proj_matrices[f"stage{s}"][:, i], batch)
        return self._cascade(views, depth_values[:, 0], depth_values[:, -1], tmp, policy="cache", debug=debug,
                             autocast_dtype=autocast_dtype)

    # ------------------------------------------------------------------ streaming call
    def infer(self, ref_image: torch.Tensor, ref_proj: torch.Tensor,
              sources: Sequence[tuple[torch.Tensor, torch.Tensor]], depth_min: float | torch.Tensor,
              depth_max: float | torch.Tensor, tmp: float | Sequence[float] | None = None, *,
              source_features: str = "recompute", keep_volumes: bool = False,
              autocast_dtype: torch.dtype | None = None, debug: DebugRecord | None = None) -> dict[str, Any]:
        """Depth of the reference from any number of source views, streamed one at a time.

        ref_image (B,3,H,W) normalised (``normalize_image``), ref_proj (B,2,4,4) at image
        resolution (``make_proj``); ``sources[i]`` -> (image (B,3,H,W), proj (B,2,4,4)), indexed
        lazily and possibly several times (see ``sources.py`` for ``source_features``);
        depth_min/max scalars or (B,); ``tmp`` defaults to the variant's ``official_temperatures``.
        Returns the official-style dict (``refined_depth`` and ``photometric_confidence`` are
        (B,H,W)); with ``keep_volumes=False`` the per-stage D-volumes are left out.
        """
        if len(sources) < 1:
            raise EstimationError("MVSFormer needs at least one source view")
        B = ref_image.shape[0]
        dev = ref_image.device
        dmin = torch.as_tensor(depth_min, dtype=torch.float32, device=dev).reshape(-1).expand(B)
        dmax = torch.as_tensor(depth_max, dtype=torch.float32, device=dev).reshape(-1).expand(B)
        if not bool(torch.all((dmin > 0) & (dmax > dmin))):
            raise EstimationError(f"invalid depth range ({float(dmin[0])}, {float(dmax[0])}): need 0 < min < max")
        H, W = ref_image.shape[-2:]
        n = len(self.config.num_hypotheses)

        projs: dict[int, torch.Tensor] = {0: ref_proj}

        def image(i: int) -> torch.Tensor:  # one access of sources[i - 1] per backbone pass
            if i == 0:
                img = ref_image
            else:
                img, projs[i] = sources[i - 1]
            if img.dim() == 3:
                img = img.unsqueeze(0)
            if tuple(img.shape[-2:]) != (H, W):
                raise EstimationError(f"source view {i - 1} is {tuple(img.shape[-2:])}, the reference {(H, W)}",
                                      fix="resize the views to one size first")
            return img.to(dev)

        def proj(i: int, s: int) -> torch.Tensor:
            if i not in projs:
                projs[i] = sources[i - 1][1]
            return stage_proj(projs[i].reshape(-1, 2, 4, 4).to(dev), s, n)

        tmp = self.config.official_temperatures if tmp is None else tmp
        views = _Views(1 + len(sources), image, proj)
        return self._cascade(views, dmin, dmax, tmp, policy=source_features, debug=debug,
                             autocast_dtype=autocast_dtype, keep_volumes=keep_volumes)

    # ------------------------------------------------------------------ the cascade
    def _cascade(self, views: _Views, depth_min: torch.Tensor, depth_max: torch.Tensor,
                 tmp: float | Sequence[float], policy: str, debug: DebugRecord | None,
                 autocast_dtype: torch.dtype | None, keep_volumes: bool = True) -> dict[str, Any]:
        if policy not in POLICIES:
            raise InputError(f"unknown source_features {policy!r}", fix=f"use one of {sorted(POLICIES)}")
        num_stages = len(self.stages)
        temps = _temperatures(tmp, num_stages)
        ref = views.image(0)  # B,3,H,W
        B, _, H, W = ref.shape
        dev_type = ref.device.type

        def amp():
            if autocast_dtype is None or autocast_dtype == torch.float32:
                return contextlib.nullcontext()
            return torch.autocast(device_type=dev_type, dtype=autocast_dtype)

        if views.batch is not None:  # every view in one feature batch
            with amp():
                feats = [f.reshape(B, views.count, *f.shape[1:])
                         for f in self.features(views.batch, record=debug)]  # 4 x B,V,C_s,h_s,w_s
            ref_feats = [f[:, 0] for f in feats]  # 4 x B,C_s,h_s,w_s

            def source_feature(i: int, s: int) -> torch.Tensor:
                return feats[s - 1][:, i + 1]  # B,C_s,h_s,w_s
        else:
            with amp():
                ref_feats = self.features(pad_image(ref), record=debug)  # 4 x B,C_s,h_s,w_s
            source_feature = SourceFeatureStore(self.features, lambda i: pad_image(views.image(i + 1)), policy,
                                                amp).feature
        del ref
        Hp, Wp = ref_feats[-1].shape[-2:]

        outputs: dict[str, Any] = {}
        conf_sum = torch.zeros(B, Hp, Wp, dtype=torch.float32, device=ref_feats[0].device)  # B,Hp,Wp
        stage_out: dict[str, torch.Tensor] = {}
        for si, stage in enumerate(self.stages):
            s = si + 1
            ref_feat = ref_feats[si]  # B,C_s,h_s,w_s
            h, w = ref_feat.shape[-2:]
            D = self.config.num_hypotheses[si]
            if si == 0:
                hyps = initial_inverse_hypotheses(depth_min.float(), depth_max.float(), D, h, w)  # B,D,h,w
            else:
                hyps = refined_inverse_hypotheses(stage_out["depth"].detach(), stage_out["depth_values"], D,
                                                  self.config.range_ratios[si], h, w)  # B,D,h,w
            acc = CostAccumulator(ref_feat, hyps, views.proj(0, s), self.config.groups, stage.visibility,
                                  keep_weights=debug is not None, with_similarity=not self.training)
            if debug is not None:
                debug(f"features_stage{s}", ref_feat)
            for i in range(views.count - 1):
                feat = source_feature(i, s)  # B,C_s,h_s,w_s
                if debug is not None:
                    debug(f"features_stage{s}", feat)
                acc.add(feat, views.proj(i + 1, s))
                del feat
            volume = acc.fused()  # B,G,D,h,w
            if debug is not None:
                debug(f"stage{s}_vis_weight", torch.cat(acc.visibility_weights, dim=1))
                debug(f"stage{s}_cost_volume", volume)
            with amp():
                stage_out = stage(volume, hyps, temps[si])  # dict of B,D,h,w / B,h,w
            del volume
            if not self.training:
                stage_out["sim_depth"] = similarity_depth(acc.similarity, hyps)  # B,h,w
            del acc
            stage_out["photometric_confidence"] = upsample_nearest(stage_out["photometric_confidence"], (Hp, Wp))
            conf_sum += stage_out["photometric_confidence"]  # B,Hp,Wp
            if not keep_volumes:  # the next stage needs only depth and depth_values
                del stage_out["prob_volume"], stage_out["prob_volume_pre"]
                if si > 0:
                    del outputs[f"stage{s - 1}"]["depth_values"]
            outputs[f"stage{s}"] = stage_out
            ref_feats[si] = None  # type: ignore[call-overload]
        outputs.update(stage_out)
        outputs["refined_depth"] = stage_out["depth"]
        outputs["photometric_confidence"] = conf_sum / num_stages
        return _crop_outputs(outputs, H, W, Hp, keep_volumes)


def _crop_outputs(outputs: dict[str, Any], H: int, W: int, Hp: int, keep_volumes: bool) -> dict[str, Any]:
    """Crop every map from the padded grid back to the image (scale taken from each map's height)."""
    volumes = ("prob_volume", "prob_volume_pre", "depth_values")

    def crop(t: torch.Tensor) -> torch.Tensor:
        f = Hp // t.shape[-2]
        h, w = -(-H // f), -(-W // f)
        if t.shape[-2:] == (h, w):
            return t
        return t[..., :h, :w]

    out: dict[str, Any] = {}
    for k, v in outputs.items():
        if isinstance(v, dict):
            out[k] = {kk: crop(vv) for kk, vv in v.items() if keep_volumes or kk not in volumes}
        elif keep_volumes or k not in volumes:
            out[k] = crop(v)
    return out


def build_mvsformer(variant: str | Variant = "mvsformer") -> MVSFormer:
    """A randomly initialised MVSFormer in eval mode: ``mvsformer``/``twins`` or ``mvsformer-p``/``dino``.

    Load weights with ``mvsrecon.model.keymap.load_official_state_dict(model, state_dict)``.
    """
    return MVSFormer(get_variant(variant)).eval()
