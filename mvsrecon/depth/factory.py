"""Choosing and building a depth estimator by name (``--estimator``)."""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..model.variants import VARIANTS
from .base import DepthEstimator
from .config import ESTIMATORS


def resolve_estimator(name: str = "auto", *, home: str | Path | None = None) -> str:
    """The concrete estimator ``name`` stands for: ``auto`` picks MVSFormer when its weights are
    installed (mvsformer first, then mvsformer-p), else the weights-free plane sweep."""
    from ..model.weights import installed_weights

    name = name.lower()
    if name not in ESTIMATORS:
        raise InputError(f"unknown --estimator {name!r}", fix=f"use one of: {', '.join(ESTIMATORS)}")
    if name != "auto":
        return name
    for variant in VARIANTS:
        if installed_weights(variant, home):
            return variant
    return "planesweep"


def make_estimator(name: str = "auto", *, device: str = "auto", home: str | Path | None = None,
                   weights: str | Path | None = None, temperatures: tuple[float, ...] | None = None,
                   precision: str = "auto") -> DepthEstimator:
    """Build the estimator ``name`` (see :func:`resolve_estimator`) ready to run on ``device``.

    ``weights`` loads a specific checkpoint instead of the installed one, ``temperatures`` replace
    the variant's and ``precision`` sets its arithmetic (MVSFormer only).
    """
    name = resolve_estimator(name, home=home)
    if name == "planesweep":
        from .planesweep import PlaneSweepEstimator

        return PlaneSweepEstimator()
    from ..model.weights import installed_weights, load_mvsformer
    from ..utils.device import resolve_device
    from ..utils.files import sha256_file
    from .mvsformer import MVSFormerEstimator

    dev = resolve_device(device)
    model = load_mvsformer(name, path=weights, home=home, device=dev)
    path = Path(weights) if weights else installed_weights(name, home)
    return MVSFormerEstimator(model, name, weights_sha256=sha256_file(path), device=dev,
                              temperatures=temperatures, precision=precision)
