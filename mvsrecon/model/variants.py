"""The MVSFormer variants: one row each, holding everything that is per variant (torchvision ``Weights`` style).

A row gives the architecture, the names a user may type, where the release is published, the
test temperatures and (computed from our own network through the official key table) the
manifest of keys, shapes and dtypes that a checkpoint of the variant must hold.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from ..errors import InputError

_RELEASE = ("official release of ewrfcas/MVSFormer (README 'Test' section, OneDrive folder): "
            "{zip} holds best.pth + config.json; pass that .zip or best.pth")


@dataclass(frozen=True)
class Variant:
    """One MVSFormer variant."""

    name: str
    """Our name: ``mvsformer`` or ``mvsformer-p``."""
    aliases: tuple[str, ...]
    """Other accepted spellings, the official code's name (``twins`` / ``dino``) first."""
    vit: str
    """``twins`` (Twins-SVT-small, trained with the rest) or ``dino`` (DINO ViT-S/16)."""
    freeze_vit: bool
    """The ViT runs without gradients (official ``fix``)."""
    official_class: str
    """The official ``nn.Module`` the released checkpoints were saved from."""
    description: str
    release: str
    """Where the official release is published and what file to take from it."""
    url: str | None = None
    """A direct download URL when one is known; ``mvsrecon weights download --url`` overrides it."""
    sha256: str | None = None
    """Expected sha256 of the downloaded file when known (None: verified by the manifest only)."""
    temperatures: tuple[float, ...] = (5.0, 2.5, 1.5, 1.0)
    """Per-stage soft-argmax temperatures of the paper (TMLR 2022, Sec. 3.3): the depth estimator's default."""
    official_temperatures: tuple[float, ...] = (5.0, 5.0, 5.0, 1.0)
    """The official test script's ``--tmps 5,5,5,1``: the default of ``MVSFormer.infer``."""
    num_hypotheses: tuple[int, ...] = (32, 16, 8, 4)
    """Depth hypotheses per stage (official ``ndepths``)."""
    range_ratios: tuple[float, ...] = (4.0, 2.67, 1.5, 1.0)
    """Half-width of stage s >= 2's range in units of the previous stage's inverse-depth step
    (official ``depth_interals_ratio``; the first entry is unused: stage 1 covers the full range)."""
    feature_channels: tuple[int, ...] = (8, 16, 32, 64)
    """FPN channels at scales 1, 1/2, 1/4, 1/8 (official ``feat_chs``)."""
    groups: int = 8
    """Correlation groups, also the U-Nets' base width (official ``base_ch``)."""
    vit_scale: float = 0.5
    """The ViT sees the image resized by this factor (official ``vit_args.rescale``)."""

    def manifest(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """{official key: (shape, dtype)} that a checkpoint of this variant must hold, in official order."""
        return {k: (shape, dtype) for k, shape, dtype in _manifest(self.name)}


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("mvsformer", ("twins",), "twins", False, "models.mvsformer_model.TwinMVSNet",
            "MVSFormer: FPN + trainable Twins-SVT-small (alt_gvt_small)",
            _RELEASE.format(zip="MVSFormer.zip (DTU) or MVSFormer-Blended.zip (BlendedMVS fine-tune)")),
    Variant("mvsformer-p", ("dino", "mvsformer_p"), "dino", True, "models.mvsformer_model.DINOMVSNet",
            "MVSFormer-P: FPN + frozen DINO ViT-S/16 with [CLS]-attention GLU",
            _RELEASE.format(zip="MVSFormer-P.zip")),
)}


def get_variant(name: str | Variant) -> Variant:
    """The row of ``name``: ours or an alias, case-insensitive (a row is returned as is)."""
    if isinstance(name, Variant):
        return name
    key = str(name).lower()
    for v in VARIANTS.values():
        if key == v.name or key in v.aliases:
            return v
    raise InputError(f"unknown MVSFormer variant {name!r}",
                     fix="use one of: " + ", ".join(n for v in VARIANTS.values() for n in (v.name, *v.aliases)))


@functools.lru_cache(maxsize=None)
def _manifest(name: str) -> tuple:
    from .keymap import ours_to_official  # noqa: PLC0415  (keymap and mvsformer import this module)
    from .mvsformer import build_mvsformer  # noqa: PLC0415

    with torch.device("meta"):  # shapes and dtypes only: no memory, no draw from the global RNG
        sd = ours_to_official(build_mvsformer(name).state_dict(), name)
    return tuple((k, tuple(v.shape), v.dtype) for k, v in sd.items())
