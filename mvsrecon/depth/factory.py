"""Choosing and building a depth estimator by name (``--estimator``)."""
from __future__ import annotations

from pathlib import Path

import torch

from ..errors import InputError
from .base import DepthEstimator

ESTIMATORS = ("auto", "mvsformer", "mvsformer-p", "planesweep")


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` -> cuda when available else cpu; ``cuda`` without a GPU is a clear error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda was asked for, but torch sees no CUDA GPU",
                         fix="use --device cpu (or auto), or install a CUDA build of torch")
    try:
        return torch.device(device)
    except RuntimeError as e:
        raise InputError(f"unknown device {device!r}", fix="use auto, cpu or cuda") from e


def resolve_estimator(name: str = "auto", *, home: str | Path | None = None) -> str:
    """The concrete estimator ``name`` stands for: ``auto`` picks MVSFormer when its weights are
    installed (mvsformer first, then mvsformer-p), else the weights-free plane sweep."""
    from ..model.weights import installed_weights

    name = name.lower()
    if name not in ESTIMATORS:
        raise InputError(f"unknown estimator {name!r}", fix=f"use one of: {', '.join(ESTIMATORS)}")
    if name != "auto":
        return name
    for variant in ("mvsformer", "mvsformer-p"):
        if installed_weights(variant, home):
            return variant
    return "planesweep"


def make_estimator(name: str = "auto", *, device: str = "auto", home: str | Path | None = None,
                   weights: str | Path | None = None, temperatures: tuple[float, ...] | None = None,
                   autocast: str | None = None) -> DepthEstimator:
    """Build the estimator ``name`` (see :func:`resolve_estimator`) ready to run on ``device``.

    ``weights`` loads a specific checkpoint instead of the installed one (MVSFormer only).
    """
    name = resolve_estimator(name, home=home)
    if name == "planesweep":
        from .planesweep import PlaneSweepEstimator

        return PlaneSweepEstimator()
    from ..model.weights import installed_weights, load_mvsformer, sha256_file
    from .mvsformer import PAPER_TEMPERATURES, MVSFormerEstimator

    dev = resolve_device(device)
    model = load_mvsformer(name, path=weights, home=home, device=dev)
    path = Path(weights) if weights else installed_weights(name, home)
    return MVSFormerEstimator(model, name, weights_sha256=sha256_file(path), device=dev,
                              temperatures=temperatures or PAPER_TEMPERATURES, autocast=autocast)
