"""`mvsrecon train [CONFIG] [key=value ...] --out RUN [--resume]`: train MVSFormer with the official recipe."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from mvsrecon.pipeline.options import DEVICES

from .app import app, console, err_console
from .options import RUN_PANEL, THREADS_HELP, metavar
from .progress import ProgressView

AMP_MODES = ("bf16", "fp16")
"""mvsrecon.train.config.AMP_MODES, without importing torch (tests/test_help.py holds them equal)."""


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
        None, metavar="[PRESET|CONFIG] [KEY=VALUE]...", help="A preset (dtu-mvsformer, dtu-mvsformer-p, blended-mvsformer, synthetic) or a .json/.toml "
                   "config file, then key=value options (e.g. data.root=/data/dtu optim.lr=1e-4). "
                   "With --resume and nothing here, the run's own config (RUN/stage.json) is used."),
    out: Path = typer.Option(..., "--out", help="Run folder: stage.json, log.csv, checkpoints/, model.pth."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from checkpoints/last.pt."),
    data: Optional[Path] = typer.Option(None, "--data", help="Dataset folder (same as data.root=...)."),
    device: str = typer.Option("auto", metavar=metavar(DEVICES), rich_help_panel=RUN_PANEL,
                               help="auto (cuda when there is one, else cpu), cpu, cuda or cuda:N."),
    amp: Optional[str] = typer.Option(None, "--amp", metavar=metavar(AMP_MODES),
                                      help="bf16 or fp16 autocast (default float32)."),
    workers: int = typer.Option(0, help="Data-loading worker processes."),
    threads: Optional[int] = typer.Option(None, rich_help_panel=RUN_PANEL, help=THREADS_HELP),
    stop_at_step: Optional[int] = typer.Option(None, "--stop-at-step",
                                               help="End this session after this step (resume later)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Train MVSFormer or MVSFormer-P; the exported RUN/model.pth loads like an official best.pth."""
    import json

    from rich.table import Table

    from mvsrecon.pipeline.checks import check_output_folder
    from mvsrecon.pipeline.options import check_device, check_threads
    from mvsrecon.stage import read_marker
    from mvsrecon.train import TrainOptions, load_config, train
    from mvsrecon.utils.limits import INT32_MAX, available_cpus, check_int

    check_device(device)
    check_threads(threads)
    check_int("--workers", workers, 0, available_cpus(), fix="0 loads the data in the main process")
    check_int("--stop-at-step", stop_at_step, 1, INT32_MAX)
    check_output_folder(out, "--out")
    config_spec, overrides = split_specs(list(specs or []))
    if data is not None:
        overrides.append(f"data.root={json.dumps(str(data))}")
    marker = read_marker(out) if resume and config_spec is None else None
    conf = load_config(marker["config"] if marker else config_spec, overrides)
    opts = TrainOptions(device=device, amp=amp, workers=workers, threads=threads, stop_at_step=stop_at_step)
    with ProgressView(err_console) as view:
        s = train(conf, out, resume=resume, options=opts, progress=view if progress else None)

    table = Table(title=f"training ({s.seconds:.1f} s)", show_header=False)
    table.add_row("variant / data", f"{s.variant} / {s.dataset}")
    table.add_row("steps", f"{s.start_step} → {s.step} of {s.total_steps}")
    if s.first_loss is not None:
        table.add_row("loss", f"{s.first_loss:.4f} → {s.last_loss:.4f}")
        table.add_row("time per step", f"{s.seconds_per_step:.2f} s")
    table.add_row("log", str(out / "log.csv"))
    table.add_row("checkpoint", str(s.checkpoint or "-"))
    table.add_row("model", str(s.model or "-"))
    console.print(table)
    if s.model:
        console.print(f"use it: [bold]mvsrecon weights import {s.model} --variant {s.variant}[/] "
                      f"or [bold]mvsrecon infer WORKSPACE --estimator {s.variant} --weights {s.model}[/]")
    if s.step < s.total_steps:
        console.print(f"resume with: mvsrecon train --out {out} --resume")
