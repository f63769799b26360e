"""SfM poses on the six Strecha sets (real 3072x2048 photos with LIDAR-registered cameras) against
the truth, for several camera settings.

    git clone https://github.com/openMVG/SfM_quality_evaluation /data/strecha   # outside this repo
    python bench/strecha.py --root /data/strecha/Benchmarking_Camera_Calibration_2008
    python bench/strecha.py --root ... --sets fountain-P11,castle-P19 --modes defaults,per-photo,single,calibrated
    python bench/strecha.py --root ... --sets castle-P30,Herz-Jesus-P25 --modes defaults,vocabtree

Modes (``run_sfm`` configs, each run in a fresh process):

- ``defaults``: the defaults (``--cameras auto``: photos of one size without EXIF share one camera,
  whose principal point the final bundle adjustment refines).
- ``per-photo``: ``--cameras per-photo --no-refine-principal-point``, the defaults before
  ``--cameras auto`` (COLMAP's AUTO mode: one camera per photo without EXIF).
- ``single``: ``--cameras single --no-refine-principal-point`` (what ``--single-camera`` was).
- ``calibrated``: ``--camera-model PINHOLE --camera-params`` from the set's ``K.txt``: the pipeline
  with the true intrinsics, its ceiling.
- ``vocabtree``: the defaults with ``--matcher vocabtree`` (retrieval instead of every pair).

A ``.camera`` file holds K (3 rows), distortion, R (camera-to-world, 3 rows), the camera centre in
metres and the image size. The estimated centres are fitted to the true ones by a similarity
(Umeyama); centre errors are in millimetres after that fit, rotation errors (degrees) between each
estimated rotation, carried by the fit's rotation, and the true one. Prints a markdown table with
the load average; the photos are read where ``--root`` points, never copied.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, print_result, print_table, run_child  # noqa: E402
from sfm import aligned_errors, model_poses, rotations_and_centres  # noqa: E402 - bench/sfm.py's pose reading and alignment

SETS = ("fountain-P11", "Herz-Jesus-P8", "entry-P10", "castle-P19", "Herz-Jesus-P25", "castle-P30")
MODES = ("defaults", "per-photo", "single", "calibrated", "vocabtree")


def true_cameras(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{photo name: (world-to-camera rotation, centre in metres)} from ``gt_dense_cameras/*.camera``
    (the centre as the file gives it, not through a pose: its R has six digits)."""
    out = {}
    for f in sorted((folder / "gt_dense_cameras").glob("*.camera")):
        v = np.array(f.read_text().split(), float)
        out[f.name[: -len(".camera")]] = (v[12:21].reshape(3, 3).T, v[21:24])
    return out


def calibrated_params(folder: Path) -> str:
    """PINHOLE "fx,fy,cx,cy" from ``images/K.txt`` (COLMAP's pixel convention equals Strecha's here)."""
    K = np.array((folder / "images" / "K.txt").read_text().split(), float).reshape(3, 3)
    return ",".join(f"{x:g}" for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


def pose_errors(est: dict[str, tuple[np.ndarray, np.ndarray]], gt: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    """Centre errors (mm) and rotation errors (deg) after bench/sfm.py's similarity fit."""
    found = aligned_errors(est, gt)
    if found is None:
        return {}
    rot, centre, _ = found
    centre = centre * 1000
    return {"centre_median_mm": float(np.median(centre)), "centre_mean_mm": float(centre.mean()),
            "centre_max_mm": float(centre.max()), "rot_median_deg": float(np.median(rot)),
            "rot_max_deg": float(rot.max())}


def config(mode: str, folder: Path, threads: int | None):
    from mvsrecon.sfm import SfMConfig

    kw = {"threads": threads}
    if mode == "per-photo":
        kw.update(cameras="per-photo", refine_principal_point=False)
    elif mode == "single":
        kw.update(cameras="single", refine_principal_point=False)
    elif mode == "calibrated":
        kw.update(camera_model="PINHOLE", camera_params=calibrated_params(folder))
    elif mode == "vocabtree":
        kw.update(matcher="vocabtree")
    return SfMConfig(**kw)


def child(args) -> None:
    from mvsrecon.sfm import run_sfm

    folder, out = Path(args.root) / args.set, Path(args.sfm_out)
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    s = run_sfm(config(args.mode, folder, args.threads), folder / "images", out)
    total = time.perf_counter() - start
    import pycolmap

    cameras = [[round(float(p), 2) for p in c.params] for c in pycolmap.Reconstruction(str(out / "sparse")).cameras.values()]
    poses = rotations_and_centres(model_poses(out / "sparse"))
    emit({"set": args.set, "mode": args.mode, "images": s.images, "registered": s.registered, "total_s": total,
          "times": s.times, "pairs": s.planned_pairs, "cameras": cameras, "refined": s.refined_principal_points,
          "errors": pose_errors(poses, true_cameras(folder))})


def _step(r: dict, prefix: str) -> float:
    return sum(sec for name, sec in r["times"] if name.startswith(prefix))


HEADER = ("| set | mode | registered | centre median / mean / max mm | rotation median / max ° | cameras | "
          "principal point px (first camera) | pairs | extract s | match s | map s | SfM s |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|")


def row(r: dict) -> str:
    e, cam = r["errors"], r["cameras"][0]
    pp = f"{cam[2]:.1f}, {cam[3]:.1f}" if r["mode"] == "calibrated" else f"{cam[1]:.1f}, {cam[2]:.1f}"  # PINHOLE / SIMPLE_RADIAL
    return (f"| {r['set']} | {r['mode']} | {r['registered']}/{r['images']} | {e['centre_median_mm']:.1f} / "
            f"{e['centre_mean_mm']:.1f} / {e['centre_max_mm']:.1f} | {e['rot_median_deg']:.3f} / {e['rot_max_deg']:.3f} | "
            f"{len(r['cameras'])}{' (pp refined)' if r['refined'] else ''} | {pp} | {r['pairs']} | "
            f"{_step(r, 'extracting'):.0f} | {_step(r, 'matching'):.0f} | {_step(r, 'mapping'):.0f} | {r['total_s']:.0f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="the Benchmarking_Camera_Calibration_2008 folder")
    p.add_argument("--sets", default=",".join(SETS))
    p.add_argument("--modes", default="defaults,calibrated", help=f"comma-separated, of: {', '.join(MODES)}")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default="/tmp/bench_strecha")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--set", help=argparse.SUPPRESS)
    p.add_argument("--mode", help=argparse.SUPPRESS)
    p.add_argument("--sfm-out", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args)
        return
    modes = args.modes.split(",")
    if set(modes) - set(MODES):
        p.error(f"unknown modes {sorted(set(modes) - set(MODES))}: choose from {', '.join(MODES)}")
    results = []
    print(f"load before: {os.getloadavg()}", flush=True)
    for name in args.sets.split(","):
        if not (Path(args.root) / name / "images").is_dir():
            print(f"# skipping {name}: no {Path(args.root) / name / 'images'}", flush=True)
            continue
        for mode in modes:  # the modes take turns within each set
            cmd = [__file__, "--child", "--root", args.root, "--set", name, "--mode", mode,
                   "--sfm-out", str(Path(args.out) / f"{name}_{mode}")]
            r = run_child(cmd + (["--threads", str(args.threads)] if args.threads else []))
            if "error" in r:
                print(f"# {name} {mode}: {r['error']}\n{r.get('stderr', '')}", flush=True)
                continue
            results.append(r)
            print_result(r, row)
    print_table(HEADER, results, row)


if __name__ == "__main__":
    main()
