"""The trainer: ``train(config, run_dir, *, resume=False, options=None, progress=None) -> TrainSummary``.

Each optimiser step takes the step's batch (``sampler.py`` / ``batch.py``), splits it into
sub-batches of the size table's entry, accumulates ``loss / n_sub`` gradients over them
(official gradient accumulation), then steps AdamW and the warm-up + cosine schedule.
Every ``checkpoint_every`` steps and at the end it writes a resumable checkpoint and
exports ``model.pth`` with the official key names (layout in ``checkpoint.py``).

Training is a stage (``mvsrecon.stage``): ``RUN/stage.json`` holds the config, its hash and
the :class:`TrainSummary`; it is written when a run starts and after every checkpoint, and is
complete once the last step is checkpointed. Progress goes only to ``progress(Event)``: a
"start" over the schedule's steps, an "item" per step (info: loss, lrs, samples_per_s, size,
seconds) and an "end" with the summary.

``resume`` restores the model, optimiser, scheduler, scaler and RNG states of
``checkpoints/last.pt`` and continues at its step; since a batch is a pure function of
(seed, step), the resumed run computes the same losses as an uninterrupted one (on
deterministic CPU kernels). A non-finite loss stops the run with a TrainingError before
the optimiser touches the weights; the last good checkpoint stays as it was. (With fp16
autocast a non-finite loss is first treated as a scaler overflow: its step is skipped,
and only ``FP16_OVERFLOW_LIMIT`` of them in a row stop the run.)
"""
from __future__ import annotations

import csv
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import torch

from ..config import config_hash, to_dict
from ..errors import InputError, MvsreconError, StageConfigError
from ..model import build_mvsformer
from ..model.twins import install_drop_path
from .batch import BatchSource, stage_projections
from .checkpoint import (export_model, initial_state_dict, load_training_state, save_training_state,
                         set_rng_state)
from ..stage import Progress, check_stage, emit, marker_path, write_marker
from ..utils.device import resolve_device
from ..utils.isolated import ignore_stop_signals
from .config import AMP_MODES, TrainConfig, TrainOptions
from .datasets import TrainingSet, open_training_set
from .loss import cascade_loss
from .sampler import BatchPlan, MultiScaleSampler
from .schedule import build_optimizer, build_scheduler, group_lrs, reset_group_settings

STAGE = "train"
FP16_OVERFLOW_LIMIT = 20
LOG_COLUMNS = ["step", "epoch", "loss", "stage1", "stage2", "stage3", "stage4", "lr_cnn", "lr_vit", "height",
               "width", "sub_batch", "seconds", "samples_per_s"]


class TrainingError(MvsreconError):
    """Training cannot go on (non-finite loss, a run folder in another state)."""


@dataclass
class TrainSummary:
    """What a ``train`` call did; also the summary in ``RUN/stage.json``."""

    variant: str
    dataset: str
    """What the training set holds (kind, samples, scenes, folder)."""
    steps_per_epoch: int
    total_steps: int
    """The schedule's length."""
    start_step: int
    """Steps already done when this call began (0, or the resumed checkpoint's)."""
    step: int
    """Steps done when it ended (or at its last checkpoint, in the marker)."""
    first_loss: float | None = None
    """Loss of this call's first and last step (None: it ran none)."""
    last_loss: float | None = None
    seconds: float = 0.0
    seconds_per_step: float | None = None
    model: Path | None = None
    """The exported ``model.pth`` (official key names), once one was written."""
    checkpoint: Path | None = None
    """The resumable ``checkpoints/last.pt``, once one was written."""


# ----------------------------------------------------------------------------- run folder

def _check_run_dir(run_dir: Path, config: TrainConfig, resume: bool) -> Path | None:
    """Validate the folder for a new run or a resume; returns the checkpoint to resume from."""
    last = run_dir / "checkpoints" / "last.pt"
    if not resume:
        if marker_path(run_dir).exists() or last.exists():
            raise TrainingError("the folder already holds a training run", run_dir,
                                "pass --resume to continue it, or choose a new --out folder")
        return None
    if not last.is_file():
        raise InputError("nothing to resume: the run folder has no checkpoints/last.pt", run_dir,
                         "start a new run without --resume, or point --out at an existing run")
    try:
        state = check_stage(run_dir, STAGE, config, restart=False)
    except StageConfigError as e:
        raise StageConfigError(e.message, e.path, "resume with the run's own config (`mvsrecon train --out RUN "
                                                  "--resume`, no CONFIG), or start a new run; to continue under "
                                                  "a new recipe set init_weights to RUN/checkpoints/last.pt in a "
                                                  "new run folder") from e
    if state.previous is None:
        raise TrainingError("the run folder's stage.json is missing or unreadable", marker_path(run_dir),
                            "resume needs the config the run was started with")
    return last


class CsvLog:
    """``log.csv`` with one row per step; on resume rows past the checkpoint are dropped."""

    def __init__(self, path: Path, keep_until: int | None):
        self.path = path
        rows = []
        if keep_until is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if r.get("step", "").isdigit() and int(r["step"]) <= keep_until]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, LOG_COLUMNS)
            w.writeheader()
            w.writerows(rows)
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, LOG_COLUMNS)

    def write(self, row: dict[str, Any]) -> None:
        self.writer.writerow({k: row.get(k, "") for k in LOG_COLUMNS})
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def _tensorboard(run_dir: Path, enabled: bool):
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: PLC0415 - optional dependency
    except Exception:  # noqa: BLE001 - tensorboard not installed (or broken): CSV only
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


# ----------------------------------------------------------------------------- devices

def _amp_dtype(amp: str | None, device: torch.device) -> torch.dtype | None:
    if amp is None or amp in ("", "none", "fp32"):
        return None
    if amp not in AMP_MODES:
        raise InputError(f"unknown --amp {amp!r}", fix="use bf16 or fp16 (or leave it out for float32)")
    if amp == "fp16" and device.type != "cuda":
        raise InputError("fp16 autocast needs CUDA", fix="use --amp bf16 on the CPU, or no --amp")
    return torch.bfloat16 if amp == "bf16" else torch.float16


# ----------------------------------------------------------------------------- helpers

def _batches(source: BatchSource, start: int, end: int, workers: int) -> Iterator[tuple[BatchPlan, dict]]:
    if workers <= 0:
        for step in range(start, end):
            yield source[step]
        return
    loader = torch.utils.data.DataLoader(source, batch_size=None, sampler=range(start, end), num_workers=workers,
                                         persistent_workers=False, prefetch_factor=2,
                                         worker_init_fn=ignore_stop_signals,  # this process stops them
                                         generator=torch.Generator().manual_seed(0))  # own RNG: keeps the global one
    yield from loader


def _sub_batches(batch: dict[str, torch.Tensor], size: int, device: torch.device) -> Iterator[dict[str, Any]]:
    B = batch["imgs"].shape[0]
    for b0 in range(0, B, size):
        sub = {k: v[b0:b0 + size].to(device, non_blocking=True) for k, v in batch.items()}
        sub["stages"] = stage_projections(sub["proj"])
        yield sub


def build_training_set(config: TrainConfig) -> TrainingSet:
    d = config.data
    return open_training_set(d.kind, d.root, scans=d.scans, lights=d.lights, num_depths=d.num_depths,
                             interval_scale=d.interval_scale)


# ----------------------------------------------------------------------------- train

def train(config: TrainConfig, run_dir: str | Path, *, resume: bool = False, options: TrainOptions | None = None,
          progress: Progress | None = None) -> TrainSummary:
    """Train ``config`` into ``run_dir`` (or continue it with ``resume``); returns what was done.

    The torch thread count and the global RNG state are the caller's again afterwards.
    """
    options = options or TrainOptions()
    config.validate()
    run_dir = Path(run_dir)
    resume_from = _check_run_dir(run_dir, config, resume)
    device = resolve_device(options.device)
    amp_dtype = _amp_dtype(options.amp, device)
    old_threads = torch.get_num_threads()
    if options.threads:
        torch.set_num_threads(int(options.threads))
    try:
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            return _train(config, run_dir, resume_from, options, progress, device, amp_dtype)
    finally:
        torch.set_num_threads(old_threads)


def _train(config: TrainConfig, run_dir: Path, resume_from: Path | None, options: TrainOptions,
           progress: Progress | None, device: torch.device, amp_dtype: torch.dtype | None) -> TrainSummary:
    t_start = time.perf_counter()
    ds = build_training_set(config)
    sampler = MultiScaleSampler(len(ds), config.scales, config.seed)
    total = config.max_steps or config.epochs * sampler.steps_per_epoch
    source = BatchSource(ds, sampler, config.data, config.augment, config.seed)

    torch.manual_seed(config.seed)  # the same initial weights every time; the generator then drives stochastic
    model = build_mvsformer(config.variant)  # depth, and train() gives the caller's state back
    init_optimizer_state = None
    if config.init_weights and resume_from is None:
        sd, init_optimizer_state = initial_state_dict(config.init_weights, model)
        model.load_state_dict(sd, strict=True)
    model.to(device).train()
    if model.config.vit == "twins":
        install_drop_path(model.features.twins)
    optimizer = build_optimizer(model, config.optim)
    if init_optimizer_state is not None:  # official fine-tune: reuse the moments, reset the learning rates
        optimizer.load_state_dict(init_optimizer_state)
        reset_group_settings(optimizer, config.optim)
    scheduler = build_scheduler(optimizer, config.optim, total)
    scaler = torch.amp.GradScaler("cuda") if amp_dtype == torch.float16 else None

    start = 0
    if resume_from is not None:
        state = load_training_state(resume_from)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        if scaler is not None and state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        set_rng_state(state["rng"])
        start = int(state["step"])
    summary = TrainSummary(variant=config.variant, dataset=ds.describe(), steps_per_epoch=sampler.steps_per_epoch,
                           total_steps=total, start_step=start, step=start, checkpoint=resume_from)
    if (run_dir / "model.pth").is_file():
        summary.model = run_dir / "model.pth"
    inputs = {"data": config.data.root}
    if resume_from is None:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_marker(run_dir, STAGE, config, inputs=inputs, summary=summary, complete=False)
    end = min(total, options.stop_at_step) if options.stop_at_step else total
    log = CsvLog(run_dir / "log.csv", keep_until=start)
    tb = _tensorboard(run_dir, options.tensorboard)
    conf_dict, conf_hash = to_dict(config), config_hash(config)
    overflows, step_seconds = 0, 0.0

    def checkpoint(step: int, epoch: int) -> None:
        ck = run_dir / "checkpoints"
        periodic = save_training_state(ck / f"step_{step:07d}.pt", model=model, optimizer=optimizer,
                                       scheduler=scheduler, scaler=scaler, step=step, config=conf_dict,
                                       config_hash=conf_hash)
        summary.checkpoint = _link_or_copy(periodic, ck / "last.pt")
        for old in sorted(ck.glob("step_*.pt"))[:-config.keep_checkpoints]:
            old.unlink(missing_ok=True)
        summary.model = export_model(run_dir / "model.pth", model, step=step, epoch=epoch)
        summary.seconds = time.perf_counter() - t_start
        write_marker(run_dir, STAGE, config, inputs=inputs, summary=summary, complete=step >= total)

    emit(progress, STAGE, "start", "steps", total=total, done=start)
    try:
        t_prev = time.perf_counter()
        for plan, batch in _batches(source, start, end, options.workers):
            lrs = group_lrs(optimizer)
            loss, parts, bad = _forward_backward(model, optimizer, batch, plan, config, device, amp_dtype, scaler)
            if bad is not None and scaler is None:
                _log_failure(log, plan, bad, lrs)
                raise _diverged(plan, bad["loss"], summary.checkpoint)
            if scaler is not None:
                overflows = 0 if bad is None else overflows + 1
                if overflows >= FP16_OVERFLOW_LIMIT:
                    raise TrainingError(f"the fp16 loss was not finite for {overflows} steps in a row "
                                        f"(step {plan.step + 1})", summary.checkpoint,
                                        "use --amp bf16 or no --amp; the last good checkpoint is kept")
            _optimizer_step(model, optimizer, scheduler, scaler, config.optim.grad_clip)
            step = plan.step + 1
            now = time.perf_counter()
            seconds, t_prev = now - t_prev, now
            speed = batch["imgs"].shape[0] / max(seconds, 1e-9)
            log.write(_log_row(plan, loss, parts, lrs, seconds, speed))
            if tb is not None:
                tb.add_scalar("train/loss", loss, step)
                for k, v in parts.items():
                    tb.add_scalar(f"train/loss_{k}", v, step)
                for k, v in lrs.items():
                    tb.add_scalar(f"train/lr_{k}", v, step)
            step_seconds += seconds
            summary.first_loss = loss if summary.first_loss is None else summary.first_loss
            summary.last_loss, summary.step = loss, step
            summary.seconds_per_step = step_seconds / (step - start)
            emit(progress, STAGE, "item", str(step), "done", total=total, done=step, loss=loss, lrs=lrs,
                 samples_per_s=speed, size=plan.size, seconds=seconds)
            if step % config.checkpoint_every == 0 or step == end:
                checkpoint(step, plan.epoch + 1)
    finally:
        log.close()
        if tb is not None:
            tb.close()
    summary.seconds = time.perf_counter() - t_start
    emit(progress, STAGE, "end", summary=summary)
    return summary


def _link_or_copy(src: Path, dst: Path) -> Path:
    """Make ``dst`` the same file as ``src`` (a hard link, else a copy), replacing it atomically."""
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
    return dst


def _forward_backward(model: torch.nn.Module, optimizer: torch.optim.Optimizer, batch: dict, plan: BatchPlan,
                      config: TrainConfig, device: torch.device, amp_dtype: torch.dtype | None, scaler
                      ) -> tuple[float, dict[str, float], dict[str, float] | None]:
    """Gradients of one step, accumulated over its sub-batches (each loss divided by their number).

    Returns (loss, {"stage1".."stage4": loss}, None or the parts of the first non-finite sub-batch
    loss). Without a gradient scaler it stops at a non-finite loss, before any backward.
    """
    optimizer.zero_grad(set_to_none=True)
    n_sub = max(1, batch["imgs"].shape[0] // plan.sub_batch)
    total, parts_sum, bad = 0.0, {f"stage{s}": 0.0 for s in range(1, 5)}, None
    for sub in _sub_batches(batch, plan.sub_batch, device):
        outputs = model(sub["imgs"], sub["stages"], sub["depth_range"], autocast_dtype=amp_dtype)  # training mode
        loss, parts = cascade_loss(outputs, sub["depth"], sub["mask"], config.stage_weights)
        value = float(loss.detach())
        if not math.isfinite(value) and bad is None:
            bad = {"loss": value, **parts}
            if scaler is None:
                break
        (scaler.scale(loss / n_sub) if scaler is not None else loss / n_sub).backward()
        total += value / n_sub
        for k in parts_sum:
            parts_sum[k] += parts[k] / n_sub
    return total, parts_sum, bad


def _optimizer_step(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler, scaler,
                    grad_clip: float | None) -> None:
    if grad_clip:
        if scaler is not None:
            scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    if scaler is not None:
        scaler.step(optimizer)  # skips the update when the gradients overflowed
        scaler.update()
    else:
        optimizer.step()
    scheduler.step()


def _diverged(plan: BatchPlan, value: float, last_ckpt: Path | None) -> TrainingError:
    kept = f" ({last_ckpt})" if last_ckpt else " (none was written yet)"
    return TrainingError(f"the loss became {value} at step {plan.step + 1} (size {plan.size[0]}x{plan.size[1]}): "
                         "training diverged; stopped before updating the weights", last_ckpt,
                         f"the last good checkpoint is kept as it was{kept}; lower optim.lr or try --amp bf16, "
                         "and start a new run with init_weights set to that checkpoint")


def _log_row(plan: BatchPlan, loss: float, parts: dict[str, float], lrs: dict[str, float], seconds: float,
             speed: float) -> dict[str, Any]:
    return {"step": plan.step + 1, "epoch": plan.epoch + 1, "loss": f"{loss:.6f}",
            **{k: f"{parts[k]:.6f}" for k in ("stage1", "stage2", "stage3", "stage4")},
            "lr_cnn": f"{lrs.get('cnn', 0.0):.6e}", "lr_vit": f"{lrs.get('vit', 0.0):.6e}", "height": plan.size[0],
            "width": plan.size[1], "sub_batch": plan.sub_batch, "seconds": f"{seconds:.3f}",
            "samples_per_s": f"{speed:.3f}"}


def _log_failure(log: CsvLog, plan: BatchPlan, bad: dict[str, float], lrs: dict[str, float]) -> None:
    log.write({"step": plan.step + 1, "epoch": plan.epoch + 1, "loss": str(bad["loss"]),
               **{k: bad.get(k, "") for k in ("stage1", "stage2", "stage3", "stage4")},
               "lr_cnn": lrs.get("cnn", ""), "lr_vit": lrs.get("vit", ""), "height": plan.size[0],
               "width": plan.size[1], "sub_batch": plan.sub_batch})
