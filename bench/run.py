"""End-to-end benchmark: ``mvsrecon run`` on a rendered scene and on real photos, stage by stage.

Each stage runs as the user runs it, through the CLI in its own process: ``mvsrecon run IMAGES
OUT --until sfm``, then ``--until infer``, then the full command (each later call reuses the
stages already cached, so its time is the new stage's). Per stage: wall time, CPU time and peak
memory of the process tree (``wait4``'s max RSS, which covers pycolmap's child process), then
the final cloud's size and, where the scene has ground truth, ``mvsrecon eval points`` against it
(F-score at tau = 1 % of the scene extent after aligning the SfM frame to the GT frame).

    python bench/run.py                                  # sample_scenes/objects + ../shared/data/temple_sparse_ring
    python bench/run.py --scenes sample --run-args "--estimator planesweep --num-src 8"
    python bench/run.py --scenes synthetic:room:12:640x480:3 data:fox

Scenes: ``sample`` (the bundled sample scene, the README's command), ``synthetic:KIND:VIEWS:WxH:SEED``
(rendered into the work folder) and ``data:NAME`` (a photo set under ``--data``, no dense GT).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_line  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
STAGES = ("sfm", "infer", "fuse")


def timed(cmd: list[str], log: Path) -> dict:
    """Run ``cmd``; wall seconds, CPU seconds and peak RSS (MB) of its process tree."""
    t0 = time.perf_counter()
    with open(log, "ab") as f:
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env={**os.environ, "COLUMNS": "140"})
        _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return {"seconds": time.perf_counter() - t0, "cpu_seconds": ru.ru_utime + ru.ru_stime,
            "peak_mb": ru.ru_maxrss / 1024.0, "returncode": p.returncode}


def resolve_scene(spec: str, work: Path, data: Path) -> tuple[str, Path, Path | None]:
    """(label, images folder, gt folder or None) of a scene spec."""
    if spec == "sample":
        return "sample_scenes/objects", ROOT / "sample_scenes" / "objects" / "images", \
            ROOT / "sample_scenes" / "objects" / "gt"
    if spec.startswith("synthetic:"):
        from mvsrecon.synthetic import SyntheticConfig, run_synthetic

        _, kind, views, size, seed = spec.split(":")
        w, h = (int(v) for v in size.lower().split("x"))
        folder = work / "scenes" / spec.replace(":", "-")
        run_synthetic(SyntheticConfig(seed=int(seed), views=int(views), width=w, height=h, kind=kind), folder)
        return f"{kind} {views}x{size} seed {seed}", folder / "images", folder / "gt"
    if spec.startswith("data:"):
        name = spec.split(":", 1)[1]
        return name, data / name / "images", None
    raise SystemExit(f"unknown scene '{spec}'")


def bench_scene(spec: str, args, work: Path) -> dict:
    label, images, gt = resolve_scene(spec, work, Path(args.data))
    out = work / "runs" / spec.replace(":", "-").replace("/", "-")
    if out.exists() and not args.keep:
        import shutil

        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    log = out.parent / (out.name + ".log")
    log.unlink(missing_ok=True)
    base = [sys.executable, "-m", "cli.main", "run", str(images), str(out), *shlex.split(args.run_args)]
    row = {"scene": label, "images": str(images), "stages": {}}
    for stage in STAGES:
        cmd = base + (["--until", stage] if stage != "fuse" else [])
        r = timed(cmd, log)
        row["stages"][stage] = r
        if r["returncode"] != 0:
            row["error"] = f"{stage} failed (exit {r['returncode']}), see {log}"
            return row
    sfm = json.loads((out / "stage.json").read_text()).get("summary", {})
    dense = json.loads((out / "dense" / "stage.json").read_text())
    fused = json.loads((out / "fusion" / "fused.ply.stage.json").read_text()).get("summary", {})
    row.update(registered=f"{sfm.get('registered', '?')}/{sfm.get('images', '?')}",
               estimator=dense.get("summary", {}).get("estimator", "?"),
               depth_maps=dense.get("summary", {}).get("depth_maps", 0), points=fused.get("points", 0))
    if gt is not None:
        metrics = out / "eval.json"
        subprocess.run([sys.executable, "-m", "cli.main", "eval", "points", str(out / "fused.ply"), str(gt),
                        "--align", str(out), "--json", str(metrics)], check=True, capture_output=True)
        m = json.loads(metrics.read_text())
        row.update(fscore=m["fscore"], precision=m["precision"], recall=m["recall"], tau=m.get("tau"))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["sample", "data:temple_sparse_ring"])
    ap.add_argument("--run-args", default="", help="extra options for `mvsrecon run`, e.g. \"--num-src 8\"")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"), help="folder of the real photo sets")
    ap.add_argument("--work", default="/tmp/mvsrecon_bench_run")
    ap.add_argument("--keep", action="store_true", help="reuse earlier outputs (times then show cache hits)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    console = Console(width=180)
    rows = []
    for spec in args.scenes:
        console.print(f"running {spec} ...")
        rows.append(bench_scene(spec, args, work))
        if "error" in rows[-1]:
            console.print(f"[red]{rows[-1]['error']}[/]")

    t = Table(title=f"mvsrecon run, end to end {args.run_args}".strip())
    for col in ("scene", "registered", "estimator", "depth maps", "points", *(f"{s} s / CPU s / peak MB" for s in STAGES),
                "total s", "F @1% (P / R)"):
        t.add_column(col, justify="right")
    for r in rows:
        st = r["stages"]
        cells = [f"{st[s]['seconds']:.0f} / {st[s]['cpu_seconds']:.0f} / {st[s]['peak_mb']:.0f}" if s in st else "-"
                 for s in STAGES]
        score = (f"{100 * r['fscore']:.1f} ({100 * r['precision']:.1f} / {100 * r['recall']:.1f})"
                 if "fscore" in r else "no GT")
        t.add_row(r["scene"], r.get("registered", "-"), r.get("estimator", "-"), str(r.get("depth_maps", "-")),
                  f"{r.get('points', 0):,}", *cells, f"{sum(v['seconds'] for v in st.values()):.0f}",
                  score if "error" not in r else "failed")
    console.print(t)
    console.print(f"machine: {machine_line()}")
    console.print("each stage: its own `mvsrecon run --until STAGE` process (earlier stages cached); "
                  "peak MB: max RSS of that process tree")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "machine": machine_line(), "rows": rows},
                                              indent=2))


if __name__ == "__main__":
    main()
