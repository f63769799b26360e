"""`mvsrecon eval depth|points`: metrics against ground truth, as a table and JSON."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .app import app, console

eval_app = typer.Typer(help="Compare depth maps or point clouds with ground truth.", no_args_is_help=True)
app.add_typer(eval_app, name="eval")


def _floats(text: Optional[str], option: str) -> list[float]:
    from mvsrecon.errors import InputError

    if not text:
        return []
    try:
        return [float(t) for t in text.split(",") if t.strip()]
    except ValueError as e:
        raise InputError(f"{option} takes comma-separated numbers, got {text!r}", fix=f"e.g. {option} 0.01,0.05") from e


def _check(json_out: Optional[Path], **positive: Optional[float]) -> None:
    """Before any work: ``--json`` can be written, and each named value (flag ``--name``) is
    positive where given."""
    from mvsrecon.errors import InputError
    from mvsrecon.pipeline.checks import check_output_folder

    from mvsrecon.utils.limits import check_float

    for name, value in positive.items():  # positive, finite, and no larger than a float32 scene's size
        check_float(f"--{name.replace('_', '-')}", value, 0, 1e12, low_open=True)
    if json_out is not None:
        if json_out.is_dir():
            raise InputError("--json is a folder", json_out, "pass a file path such as metrics.json")
        check_output_folder(json_out.parent, "the folder of --json")


def _fmt(v, pct: bool = False) -> str:
    if v is None:
        return "–"
    return f"{100 * v:.1f}%" if pct else f"{v:.4g}"


def _write_json(path: Optional[Path], data: dict) -> None:
    if path is None:
        return
    from mvsrecon.io.atomic import write_json_atomic

    write_json_atomic(path, data)
    console.print(f"wrote {path}")


def _label(key: str) -> str:
    """Row titles: within_rel_0.01 -> 'rel. error < 1%', within_abs_0.05 -> 'abs. error < 0.05'."""
    if key.startswith("within_rel_"):
        return f"rel. error < {100 * float(key[len('within_rel_'):]):g}%"
    if key.startswith("within_abs_"):
        return f"abs. error < {key[len('within_abs_'):]}"
    return {"abs_rel": "abs rel", "completeness": "completeness", "rmse": "RMSE", "mae": "MAE"}.get(key, key)


@eval_app.command("depth")
def depth_cmd(
    pred: Path = typer.Argument(..., help="Predicted depth map (.pfm, COLMAP .bin, .npy) or a folder of them."),
    gt: Path = typer.Argument(..., help="Ground-truth depth map or folder (files matched by image name)."),
    rel: str = typer.Option("0.01,0.02,0.05", "--rel", help="Relative error thresholds (comma-separated)."),
    abs_: Optional[str] = typer.Option(None, "--abs", help="Absolute error thresholds in depth units, e.g. 0.01,0.05."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the metrics as JSON here."),
    per_image: bool = typer.Option(False, "--per-image", help="Print one row per image."),
) -> None:
    """abs-rel, RMSE, % within relative / absolute thresholds and completeness over pixels valid in both."""
    rel_thresholds, abs_thresholds = _floats(rel, "--rel"), _floats(abs_, "--abs")
    _check(json_out, rel=min(rel_thresholds, default=None), abs=min(abs_thresholds, default=None))

    from mvsrecon.eval import evaluate_depth

    r = evaluate_depth(pred, gt, rel_thresholds=rel_thresholds, abs_thresholds=abs_thresholds)
    keys = (["abs_rel", "rmse", "mae"] + [f"within_rel_{t:g}" for t in r["rel_thresholds"]]
            + [f"within_abs_{t:g}" for t in r["abs_thresholds"]] + ["completeness", "pixels"])

    def cell(m: dict, k: str) -> str:
        return f"{m[k]:,}" if k == "pixels" else _fmt(m[k], pct=k.startswith("within") or k == "completeness")

    table = Table(title=f"depth ({r['images']} images)")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k in keys:
        table.add_row(_label(k), cell(r["overall"], k))
    console.print(table)
    if per_image:
        short = ["abs_rel", "rmse", keys[3] if len(keys) > 3 else "mae", "completeness", "pixels"]
        rows = Table(title="per image")
        rows.add_column("image", no_wrap=True, overflow="ellipsis", max_width=24)
        for k in short:
            rows.add_column(_label(k), justify="right")
        for m in r["per_image"]:
            rows.add_row(m["name"], *[cell(m, k) for k in short])
        console.print(rows)
    if r["unmatched_pred"] or r["unmatched_gt"]:
        console.print(f"[yellow]unmatched:[/] {len(r['unmatched_pred'])} prediction(s), "
                      f"{len(r['unmatched_gt'])} ground-truth map(s)")
    _write_json(json_out, r)


@eval_app.command("points")
def points_cmd(
    cloud: Path = typer.Argument(..., help="Point cloud to evaluate (PLY)."),
    gt: Path = typer.Argument(..., help="Ground truth: PLY cloud or mesh, or a synthetic scene's gt/ folder."),
    tau: Optional[float] = typer.Option(None, "--tau", help="Distance threshold of precision/recall/F-score "
                                                            "(default 1 % of the synthetic extent or GT bbox diagonal)."),
    bbox: Optional[str] = typer.Option(None, "--bbox", help="Crop both to xmin,ymin,zmin,xmax,ymax,zmax."),
    max_dist: Optional[float] = typer.Option(None, "--max-dist", help="Leave distances above this out of the means "
                                                                      "(DTU style)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the mesh surface sampling."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the metrics as JSON here."),
    align: Optional[Path] = typer.Option(None, "--align", help="The `mvsrecon run` output (or COLMAP model) the "
                                                               "cloud came from: align its SfM frame to the GT "
                                                               "cameras first."),
    min_views: int = typer.Option(1, "--min-views", help="Completeness over the GT surface seen by at least this "
                                                         "many GT cameras (synthetic GT): 1 all that any camera "
                                                         "sees; 2 only what MVS can triangulate."),
) -> None:
    """Accuracy and completeness (mean, median; DTU) and precision / recall / F-score at tau (Tanks and Temples)."""
    from mvsrecon.utils.limits import SEED_MAX, INT32_MAX, check_int

    check_int("--seed", seed, 0, SEED_MAX)
    check_int("--min-views", min_views, 1, INT32_MAX, fix="at most the GT cameras; 2: what MVS can triangulate")
    _check(json_out, tau=tau, max_dist=max_dist)

    from mvsrecon.eval import evaluate_points

    box = _floats(bbox, "--bbox") or None
    with console.status("computing distances"):
        m = evaluate_points(cloud, gt, tau=tau, bbox=box, max_dist=max_dist, seed=seed, align=align,
                            min_views=min_views)
    table = Table(title=f"points: {cloud.name} vs {Path(m['gt']).name} ({m['gt_kind']})")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k in ("accuracy_mean", "accuracy_median", "completeness_mean", "completeness_median", "overall"):
        table.add_row(k.replace("_", " "), _fmt(m[k]))
    table.add_row("tau", f"{m['tau']:.6g} ({m['tau_source']})")
    for k in ("precision", "recall", "fscore"):
        table.add_row(k if k != "fscore" else "F-score", _fmt(m[k], pct=True))
    table.add_row("points / GT points", f"{m['points']:,} / {m['gt_points']:,}")
    if "gt_surface" in m:
        table.add_row("GT surface", m["gt_surface"])
    table.add_row("accuracy measured to", m["accuracy_to"])
    if "alignment_rms" in m:
        table.add_row("aligned to GT cameras", f"{m['aligned_cameras']} cameras, scale {m['alignment_scale']:.4g}, "
                                               f"centre RMS {m['alignment_rms']:.3g}")
    console.print(table)
    _write_json(json_out, m)
