"""Training configs: one dataclass tree with a docstring per field, presets, JSON/TOML files.

``TrainConfig`` determines what a run computes (it is hashed into the run folder, and a
resume must use the same one); ``TrainOptions`` holds what does not change the recipe
(device, autocast, workers, threads, where to stop this session).

Presets reproduce the official MVSFormer configs (``configs/config_mvsformer.json``,
``config_mvsformer-p.json``, ``config_mvsformer_blendmvs.json``); ``synthetic`` is a tiny
CPU smoke recipe. ``load_config(spec, overrides)`` takes a preset name or a .json/.toml
file, then dotted ``key=value`` overrides (values parsed as JSON, else kept as strings).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ..config import to_dict
from ..errors import InputError

DATASET_KINDS = ("dtu", "blended", "synthetic")
SIZE_ORDERS = ("random", "cycle")
AMP_MODES = ("bf16", "fp16")

OFFICIAL_SCALES = [[512, 640], [512, 704], [512, 768], [576, 704], [576, 768], [576, 832],
                   [640, 832], [640, 896], [640, 960], [704, 896], [704, 960], [704, 1024],
                   [768, 960], [768, 1024], [768, 1088], [832, 1024], [832, 1088], [832, 1152],
                   [896, 1152], [896, 1216], [896, 1280], [960, 1216], [960, 1280], [960, 1344],
                   [1024, 1280]]
"""The official multi-scale table (H, W), smallest first; the official loader visits it largest first."""

SUB_BATCH_TWINS_DTU = {"512": 4, "576": 4, "640": 4, "704": 2, "768": 2, "832": 2, "896": 1, "960": 1, "1024": 1}
SUB_BATCH_DINO_DTU = {"512": 4, "576": 4, "640": 4, "704": 2, "768": 2, "832": 2, "896": 2, "960": 2, "1024": 2}
SUB_BATCH_TWINS_BLENDED = {"512": 4, "576": 4, "640": 2, "704": 2, "768": 2, "832": 2, "896": 1, "960": 1,
                           "1024": 1}


@dataclass
class DataConfig:
    """Which training set to read and how to draw a sample from it."""

    kind: str = "synthetic"
    """dtu (MVSNet-layout DTU training set), blended (BlendedMVS) or synthetic (`mvsrecon synthetic` scenes)."""
    root: str = ""
    """The dataset folder."""
    scans: list[str] | str | None = None
    """Scan names, or a text file listing one per line (official lists/dtu/train.txt); None: every scan found."""
    num_src: int = 4
    """Source views per sample (official training: 4, i.e. nviews 5)."""
    source_pool: int | None = None
    """Sources are drawn at random from the first N ranked ones; None: all listed (DTU), 7 (BlendedMVS), 6 (synthetic)."""
    lights: list[int] | None = None
    """DTU lighting indices 0-6 used as separate samples; None: all seven (official)."""
    num_depths: int = 192
    """Planes of the dataset's depth range definition: far = near + (num_depths - 1) * interval (official 192)."""
    interval_scale: float = 1.06
    """DTU/BlendedMVS cam-file depth interval multiplier (official 1.06)."""
    resize_range: tuple[float, float] = (1.0, 1.2)
    """Each view is resized so that the crop is this many times smaller than it (random in the range), before cropping."""
    min_resize: float = 0.45
    """Lower bound of the resize factor (official: 0.45 DTU, 0.375 BlendedMVS); raised if the crop would not fit."""
    max_resize: float = 1.0
    """Upper bound of the resize factor (1: never upsample unless the crop needs it)."""
    crop_tries: int = 20
    """Random reference crops tried until one holds valid depth at the 1/8 grid."""


@dataclass
class ScaleConfig:
    """Multi-scale batches: the size of each batch and the sub-batches that accumulate into it."""

    sizes: list[list[int]] | None = None
    """Explicit (H, W) table; None: every multiple of `multiple` with the long side and aspect in range."""
    order: str = "random"
    """random: each batch draws a size; cycle: batches walk the table in order (the official loader)."""
    min_long: int = 512
    """Shortest long side (W) when `sizes` is None."""
    max_long: int = 1280
    """Longest long side (W) when `sizes` is None."""
    min_aspect: float = 0.67
    """Smallest H/W when `sizes` is None."""
    max_aspect: float = 0.8
    """Largest H/W when `sizes` is None."""
    multiple: int = 64
    """H and W are multiples of this (the network's pyramid needs 64)."""
    batch_size: int = 8
    """Samples per optimiser step at every size (official global batch 8)."""
    sub_batch: dict[str, int] = field(default_factory=lambda: dict(SUB_BATCH_TWINS_DTU))
    """{height: samples per forward}; a size uses the entry of the largest height <= its H (gradient accumulation)."""


@dataclass
class AugmentConfig:
    """Photometric augmentation of the images (never of depth); factors drawn once per sample."""

    enabled: bool = True
    """Apply colour jitter and gamma."""
    brightness: float = 0.2
    """Brightness factor uniform in [1 - b, 1 + b]."""
    contrast: float = 0.1
    """Contrast factor uniform in [1 - c, 1 + c]."""
    saturation: float = 0.1
    """Saturation factor uniform in [1 - s, 1 + s]."""
    hue: float = 0.05
    """Hue shift uniform in [-h, h] (fraction of the hue circle)."""
    gamma: tuple[float, float] = (0.9, 1.1)
    """Gamma uniform in this range, applied after the jitter (image clipped to [0, 1])."""


@dataclass
class OptimConfig:
    """AdamW with two parameter groups, linear warm-up then cosine decay (official recipe)."""

    lr: float = 1e-3
    """Learning rate of everything but the ViT (CNNs, ViT decoder, U-Nets), weight decay 0."""
    vit_lr: float = 3e-5
    """Learning rate of the Twins-SVT backbone (unused for MVSFormer-P: its DINO ViT is frozen)."""
    weight_decay: float = 0.01
    """AdamW weight decay of the ViT group."""
    warmup_steps: int = 500
    """Linear warm-up from 0 over this many optimiser steps."""
    min_lr_ratio: float = 0.01
    """The cosine decays to this fraction of each group's learning rate at the last step."""
    grad_clip: float | None = None
    """Clip the global gradient norm to this (official: off)."""


@dataclass
class TrainConfig:
    """Everything that determines a training run (hashed; a resume must match it)."""

    variant: str = "mvsformer"
    """mvsformer (Twins, trained) or mvsformer-p (frozen DINO ViT)."""
    data: DataConfig = field(default_factory=DataConfig)
    scales: ScaleConfig = field(default_factory=ScaleConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    epochs: int = 15
    """Passes over the training samples (official configs: 15 on DTU, 10 for the BlendedMVS fine-tune)."""
    max_steps: int | None = None
    """Train (and schedule) this many optimiser steps instead of epochs x steps per epoch."""
    stage_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    """Weights of the four stages' cross-entropy losses (official: all 1)."""
    seed: int = 123
    """Seed of the model init, sample order, sizes, crops and augmentation."""
    init_weights: str | None = None
    """Start from this checkpoint (official best.pth, an exported model.pth, or a run's training checkpoint)."""
    checkpoint_every: int = 500
    """Save a resumable checkpoint (and export model.pth) every this many steps, and at the end."""
    keep_checkpoints: int = 3
    """Periodic checkpoints kept on disk (the latest is always kept)."""

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        from ..model.variants import get_variant

        get_variant(self.variant)
        d, s, o = self.data, self.scales, self.optim
        if d.kind not in DATASET_KINDS:
            raise InputError(f"unknown dataset kind {d.kind!r}", fix=f"use one of: {', '.join(DATASET_KINDS)}")
        if not d.root:
            raise InputError("no dataset folder given (data.root)", fix="pass --data FOLDER or set data.root")
        if d.num_src < 1:
            raise InputError(f"data.num_src must be >= 1, got {d.num_src}")
        lo, hi = d.resize_range
        if not 0 < lo <= hi or not 0 < d.min_resize <= d.max_resize:
            raise InputError("data.resize_range and data.min_resize/max_resize must be positive and ordered")
        if s.order not in SIZE_ORDERS:
            raise InputError(f"unknown scales.order {s.order!r}", fix=f"use one of: {', '.join(SIZE_ORDERS)}")
        if s.batch_size < 1:
            raise InputError(f"scales.batch_size must be >= 1, got {s.batch_size}")
        if s.multiple < 1 or s.multiple % 64:
            raise InputError(f"scales.multiple must be a multiple of 64, got {s.multiple}")
        if not s.sub_batch:
            raise InputError("scales.sub_batch is empty", fix='give at least one {"height": samples} entry')
        for key, n in s.sub_batch.items():
            if not str(key).isdigit() or int(n) < 1 or s.batch_size % int(n):
                raise InputError(f"scales.sub_batch entry {key!r}: {n} must be a height and a divisor of "
                                 f"batch_size {s.batch_size}")
        if len(self.stage_weights) != 4:
            raise InputError(f"stage_weights needs 4 values, got {len(self.stage_weights)}")
        if self.epochs < 1 or (self.max_steps is not None and self.max_steps < 1):
            raise InputError("epochs and max_steps must be >= 1")
        if o.lr <= 0 or o.vit_lr < 0 or o.warmup_steps < 0 or not 0 <= o.min_lr_ratio <= 1:
            raise InputError("optim: lr > 0, vit_lr >= 0, warmup_steps >= 0 and 0 <= min_lr_ratio <= 1 needed")
        if self.checkpoint_every < 1 or self.keep_checkpoints < 1:
            raise InputError("checkpoint_every and keep_checkpoints must be >= 1")


@dataclass
class TrainOptions:
    """Run options that do not change the recipe (not hashed; may differ between a run and its resume)."""

    device: str = "auto"
    """auto (CUDA when present), cpu, cuda or cuda:N."""
    amp: str | None = None
    """bf16 or fp16 autocast (fp16 with a gradient scaler); None: float32."""
    workers: int = 0
    """Data-loading worker processes (0: load in the main process)."""
    threads: int | None = None
    """CPU threads for torch (None: torch's default)."""
    stop_at_step: int | None = None
    """End this session after this step (checkpointed, resumable with --resume)."""
    tensorboard: bool = True
    """Also log to TensorBoard when it is installed."""


# ----------------------------------------------------------------------------- presets

def _set_dotted(conf: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = conf
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            raise InputError(f"unknown option {key!r}", fix=f"'{p}' is not a section of the training config")
        node = node[p]
    node[parts[-1]] = value


def _preset(variant: str, kind: str, sub_batch: Mapping[str, int], **over: Any) -> dict[str, Any]:
    conf = to_dict(TrainConfig(variant=variant))
    conf["data"].update(kind=kind)
    conf["scales"].update(sizes=[list(s) for s in reversed(OFFICIAL_SCALES)], order="cycle",
                          sub_batch=dict(sub_batch))
    for key, value in over.items():
        _set_dotted(conf, key, value)
    return conf


PRESETS: dict[str, dict[str, Any]] = {
    "dtu-mvsformer": _preset("mvsformer", "dtu", SUB_BATCH_TWINS_DTU, **{"optim.vit_lr": 3e-5}),
    "dtu-mvsformer-p": _preset("mvsformer-p", "dtu", SUB_BATCH_DINO_DTU, **{"optim.vit_lr": 1e-5}),
    "blended-mvsformer": _preset("mvsformer", "blended", SUB_BATCH_TWINS_BLENDED, **{
        "optim.lr": 2e-4, "optim.vit_lr": 1e-5, "optim.min_lr_ratio": 0.005, "epochs": 10,
        "data.min_resize": 0.375}),
    "synthetic": _preset("mvsformer-p", "synthetic", {"64": 2}, **{
        "scales.sizes": [[64, 64]], "scales.order": "random", "scales.batch_size": 2,
        "data.num_src": 2, "data.min_resize": 0.1, "epochs": 1, "max_steps": 32,
        "optim.lr": 5e-3, "optim.warmup_steps": 3, "checkpoint_every": 16}),
}
"""Named recipes: the three official ones (DTU twins / dino, BlendedMVS fine-tune of twins) and a CPU smoke run."""


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def _read_file(path: Path) -> dict[str, Any]:
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read the config file: {e.strerror}", path) from e
    try:
        data = tomllib.loads(raw.decode()) if path.suffix.lower() == ".toml" else json.loads(raw)
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"the config file is not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'}: {e}",
                         path, "fix the syntax (JSON or TOML with the TrainConfig fields)") from e
    if not isinstance(data, dict):
        raise InputError("the config file must hold a table/object of options", path)
    return data


def _build(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InputError(f"unknown training option(s): {', '.join(prefix + u for u in unknown)}",
                         fix=f"valid options{' in ' + prefix.rstrip('.') if prefix else ''}: {', '.join(fields)}")
    kwargs = {}
    for name, value in data.items():
        sub = _SECTIONS.get((cls, name))
        if sub is not None:
            if not isinstance(value, Mapping):
                raise InputError(f"option {prefix}{name} must be a table of options")
            value = _build(sub, value, f"{prefix}{name}.")
        elif isinstance(value, list) and name in _TUPLES:
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


_SECTIONS = {(TrainConfig, "data"): DataConfig, (TrainConfig, "scales"): ScaleConfig,
             (TrainConfig, "augment"): AugmentConfig, (TrainConfig, "optim"): OptimConfig}
_TUPLES = {"resize_range", "gamma", "stage_weights"}


def config_from_dict(data: Mapping[str, Any]) -> TrainConfig:
    """A TrainConfig from a (possibly partial) nested dict; unknown keys are an InputError."""
    return _build(TrainConfig, data)


def load_config(spec: str | Path | Mapping[str, Any] | None = None,
                overrides: Mapping[str, Any] | list[str] | None = None) -> TrainConfig:
    """A validated TrainConfig from a preset name, a .json/.toml file or a (partial) dict, then dotted overrides.

    ``overrides``: {"optim.lr": 1e-4} or ["optim.lr=1e-4", ...] (values parsed as JSON).
    """
    if isinstance(spec, Mapping):
        conf = to_dict(TrainConfig())
        _merge(conf, copy.deepcopy(dict(spec)))
    elif spec is None or str(spec) == "":
        conf = to_dict(TrainConfig())
    elif str(spec) in PRESETS:
        conf = copy.deepcopy(PRESETS[str(spec)])
    else:
        path = Path(spec)
        if not path.is_file():
            raise InputError(f"{spec!r} is neither a preset nor a config file", path,
                             f"use a preset ({', '.join(PRESETS)}) or a .json/.toml file")
        conf = to_dict(TrainConfig())
        _merge(conf, _read_file(path))
    items = overrides.items() if isinstance(overrides, Mapping) else [parse_override(o) for o in overrides or []]
    for key, value in items:
        _set_dotted(conf, key, value)
    from ..model.variants import get_variant

    conf["variant"] = get_variant(conf["variant"]).name  # one spelling per variant, so one config hash
    config = config_from_dict(conf)
    config.validate()
    return config


def parse_override(text: str) -> tuple[str, Any]:
    """``"a.b=value"`` -> ("a.b", value parsed as JSON, else the text)."""
    if "=" not in text:
        raise InputError(f"option {text!r} must look like key=value", fix="e.g. --set optim.lr=1e-4")
    key, value = text.split("=", 1)
    return key.strip(), _parse_value(value.strip())


def _merge(base: dict[str, Any], new: Mapping[str, Any]) -> None:
    """Merge ``new`` into the config dict ``base``: sections merge key by key, every other value
    (``scales.sub_batch`` too) is replaced whole."""
    sections = {name for (_, name) in _SECTIONS}
    for k, v in new.items():
        if k in sections and isinstance(v, Mapping) and isinstance(base.get(k), dict):
            base[k].update(copy.deepcopy(dict(v)))
        else:
            base[k] = copy.deepcopy(v)
