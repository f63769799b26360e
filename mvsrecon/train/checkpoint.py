"""Training checkpoints (resumable state) and the exported model (official key names).

A run folder::

    RUN/stage.json               the stage marker: the TrainConfig, its hash and the TrainSummary
    RUN/log.csv                  one row per optimiser step
    RUN/checkpoints/last.pt      latest resumable state (always kept)
    RUN/checkpoints/step_NNNNNNN.pt   periodic copies (the newest ``keep_checkpoints``)
    RUN/model.pth                {'state_dict': official keys, 'epoch', 'step', 'variant', 'arch'}

The training state holds the model (our names), optimiser, scheduler and gradient-scaler
state, the torch RNG states (stochastic depth) and the step; the data order needs nothing
more (``sampler.py``). Everything is plain tensors and containers, so it loads with
``torch.load(weights_only=True)``; ``model.pth`` is what ``mvsrecon weights import`` and
``--weights`` accept, like an official ``best.pth``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..errors import WeightsError
from ..io.atomic import atomic_path
from ..model.keymap import ours_to_official
from ..model.weights import describe_load_error

FORMAT = "mvsrecon-train/1"


def _save(obj: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return path


def rng_state() -> dict[str, Any]:
    """Torch CPU and CUDA generator states."""
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_training_state(path: str | Path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                        scheduler: Any, scaler: Any | None, step: int, config: dict, config_hash: str) -> Path:
    """Write a resumable checkpoint after ``step`` optimiser steps (atomically)."""
    return _save({
        "format": FORMAT, "step": int(step), "variant": model.config.name, "config": config,
        "config_hash": config_hash, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(), "scaler": None if scaler is None else scaler.state_dict(),
        "rng": rng_state(),
    }, Path(path))


def load_training_state(path: str | Path) -> dict[str, Any]:
    """The dict written by ``save_training_state``; WeightsError if unreadable or not one."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as e:
        raise WeightsError("training checkpoint not found", path) from e
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
        raise WeightsError(f"cannot read the training checkpoint: {describe_load_error(e, path)}", path,
                           "the file is corrupt; resume from an older checkpoints/step_*.pt") from e
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise WeightsError("not an mvsrecon training checkpoint", path,
                           "pass a RUN/checkpoints/*.pt file written by `mvsrecon train`")
    return state


def official_state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The model's state dict under the official key names, on the CPU, float32."""
    sd = ours_to_official(model.state_dict(), model.config.name)
    return {k: (v.detach().float() if v.is_floating_point() else v.detach()).cpu().contiguous()
            for k, v in sd.items()}


def export_model(path: str | Path, model: torch.nn.Module, *, step: int, epoch: int) -> Path:
    """Write ``{'state_dict': official keys, ...}`` like the official best.pth (no ``module.`` prefix)."""
    return _save({"state_dict": official_state_dict(model), "epoch": int(epoch), "step": int(step),
                  "variant": model.config.name, "arch": model.config.official_class}, Path(path))


def initial_state_dict(path: str | Path, model: torch.nn.Module) -> tuple[dict[str, torch.Tensor], dict | None]:
    """Weights to start from: (our-named state dict, optimiser state or None).

    Accepts an official/exported checkpoint (official keys, optionally under 'state_dict',
    'module.' prefix) or a training checkpoint of ours (which also carries the optimiser
    state, as the official BlendedMVS fine-tune reuses the DTU run's).
    """
    from ..model.keymap import official_to_ours, verify_state_dict
    from ..model.weights import read_checkpoint

    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - fall through to the checkpoint reader's messages
        state = None
    if isinstance(state, dict) and state.get("format") == FORMAT:
        if state.get("variant") != model.config.name:
            raise WeightsError(f"the checkpoint is of {state.get('variant')}, not {model.config.name}", path,
                               "set variant to match the checkpoint")
        return state["model"], state["optimizer"]
    sd = read_checkpoint(path)
    verify_state_dict(sd, model.config.name, path)
    return official_to_ours(sd, model.config.name), None
