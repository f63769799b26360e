"""`mvsrecon train [CONFIG] [key=value ...] --out RUN [--resume]`: train MVSFormer with the official recipe."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .app import app, console, err_console


def split_specs(specs: list[str]) -> tuple[str | None, list[str]]:
    """The config (a preset name or a file: the one argument without '=') and the key=value overrides."""
    from mvsrecon.errors import InputError

    config = [s for s in specs if "=" not in s]
    if len(config) > 1:
        raise InputError(f"more than one config given: {', '.join(config)}",
                         fix="pass one preset or config file, then key=value options")
    return (config[0] if config else None), [s for s in specs if "=" in s]


@app.command("train")
def train_cmd(
    specs: Optional[List[str]] = typer.Argument(
        None, help="A preset (dtu-mvsformer, dtu-mvsformer-p, blended-mvsformer, synthetic) or a .json/.toml "
                   "config file, then key=value options (e.g. data.root=/data/dtu optim.lr=1e-4). "
                   "With --resume and nothing here, the run's own config.json is used."),
    out: Path = typer.Option(..., "--out", help="Run folder: config.json, log.csv, checkpoints/, model.pth."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from checkpoints/last.pt."),
    data: Optional[Path] = typer.Option(None, "--data", help="Dataset folder (same as data.root=...)."),
    device: str = typer.Option("auto", help="auto (CUDA when present), cpu or cuda."),
    amp: Optional[str] = typer.Option(None, "--amp", help="bf16 or fp16 autocast (default float32)."),
    workers: int = typer.Option(0, help="Data-loading worker processes."),
    threads: Optional[int] = typer.Option(None, help="CPU threads for torch (default: torch's)."),
    stop_at_step: Optional[int] = typer.Option(None, "--stop-at-step",
                                               help="End this session after this step (resume later)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Train MVSFormer or MVSFormer-P; the exported RUN/model.pth loads like an official best.pth."""
    import json

    from rich.table import Table

    from mvsrecon.train import TrainOptions, load_config, train

    config_spec, overrides = split_specs(list(specs or []))
    if data is not None:
        overrides.append(f"data.root={json.dumps(str(data))}")
    if resume and config_spec is None and (out / "config.json").is_file():
        conf = load_config(json.loads((out / "config.json").read_text())["config"], overrides)
    else:
        conf = load_config(config_spec, overrides)
    opts = TrainOptions(device=device, amp=amp, workers=workers, threads=threads, progress=progress,
                        stop_at_step=stop_at_step)
    result = train(conf, out, resume=resume, options=opts, console=err_console)

    table = Table(title=f"training ({result.seconds:.1f} s)", show_header=False)
    table.add_row("variant / data", f"{conf.variant} / {conf.data.kind}: {conf.data.root}")
    table.add_row("steps", f"{result.start_step} → {result.step} of {result.total_steps}")
    if result.losses:
        table.add_row("loss", f"{result.losses[0]:.4f} → {result.losses[-1]:.4f}")
        table.add_row("time per step", f"{sum(result.step_seconds) / len(result.step_seconds):.2f} s")
    table.add_row("log", str(out / "log.csv"))
    table.add_row("checkpoint", str(result.checkpoint or "-"))
    table.add_row("model", str(result.model_path or "-"))
    console.print(table)
    if result.model_path:
        console.print(f"use it: [bold]mvsrecon weights import {result.model_path} --variant {conf.variant}[/] "
                      f"or [bold]mvsrecon infer WORKSPACE --estimator {conf.variant} --weights {result.model_path}[/]")
    if result.step < result.total_steps:
        console.print(f"resume with: mvsrecon train --out {out} --resume")

