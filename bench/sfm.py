"""SfM on the sample and the real photo sets in ../shared/data: registration, time per step,
pose agreement, and what the deterministic mapping costs.

    python bench/sfm.py                          # the sample and the three photo sets, defaults
    python bench/sfm.py --scenes temple_sparse_ring --threads 2
    python bench/sfm.py --axe-max-image-size 1600 --out /tmp/bench_sfm
    python bench/sfm.py --scenes sample,temple_sparse_ring --modes deterministic,fast --repeat 3

For each run it prints registered / total images, points, mean reprojection error, the
seconds of every step, the load average before and after, a hash of the kept model
(``sparse/``), and the agreement of the camera poses with the scene's own calibration
after a similarity alignment (Umeyama on camera centres): rotation error in degrees and
centre error as a percentage of the calibration's camera spread (the largest distance of a
camera centre from their centroid). The sample (rendered) and temple_sparse_ring have
independent ground truth; fox (COLMAP) and socketed_axe (PhotoScan) are another program's
solution. ``--modes`` runs each scene with ``deterministic`` (the default: one mapping thread)
and/or ``fast`` (``--no-deterministic``), taking turns within each of ``--repeat`` rounds; the
last table gives the median times per mode and how many different models each mode made.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import platform
import re
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from mvsrecon.geometry.align import umeyama  # noqa: E402
from mvsrecon.sfm import SfMConfig, run_sfm

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SCENES = ("sample", "temple_sparse_ring", "fox", "socketed_axe")


# ----------------------------------------------------------------------------- reference poses


def temple_poses(folder: Path) -> dict[str, np.ndarray]:
    """templeSR_par.txt: ``name k11..k33 r11..r33 t1 t2 t3``, world-to-camera -> {name: (4,4)}."""
    lines = (folder / "templeSR_par.txt").read_text().split("\n")[1:]
    poses = {}
    for line in lines:
        w = line.split()
        if len(w) != 22:
            continue
        T = np.eye(4)
        T[:3, :3] = np.array(w[10:19], float).reshape(3, 3)
        T[:3, 3] = np.array(w[19:22], float)
        poses[w[0]] = T
    return poses


def fox_poses(folder: Path) -> dict[str, np.ndarray]:
    """transforms.json: camera-to-world with OpenGL axes -> world-to-camera with OpenCV axes."""
    data = json.loads((folder / "transforms.json").read_text())
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    return {Path(f["file_path"]).name: np.linalg.inv(np.array(f["transform_matrix"]) @ flip)
            for f in data["frames"]}


def axe_poses(folder: Path) -> dict[str, np.ndarray]:
    """Socketed_axe_cameras.xml: camera-to-world (OpenCV axes) per <camera label=...>."""
    text = (folder / "Socketed_axe_cameras.xml").read_text()
    poses = {}
    for label, body in re.findall(r'<camera [^>]*label="([^"]+)"[^>]*>(.*?)</camera>', text, re.S):
        m = re.search(r"<transform>([^<]+)</transform>", body)
        if m:
            poses[label] = np.linalg.inv(np.array(m.group(1).split(), float).reshape(4, 4))
    return poses


def sample_poses(folder: Path) -> dict[str, np.ndarray]:
    """The sample's true cameras (``sparse/``, a COLMAP model)."""
    return model_poses(folder / "sparse")


REFERENCE = {"sample": sample_poses, "temple_sparse_ring": temple_poses, "fox": fox_poses, "socketed_axe": axe_poses}


def scene_folder(name: str) -> Path:
    """``sample`` is the bundled sample scene; the others are photo sets under ../shared/data."""
    return ROOT / "sample_scenes" / "objects" if name == "sample" else SHARED / name


def _center(T: np.ndarray) -> np.ndarray:
    return -T[:3, :3].T @ T[:3, 3]


def rotations_and_centres(poses: dict[str, np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: world-to-camera (4,4)} -> {name: (world-to-camera rotation (3,3), centre (3,))}."""
    return {n: (T[:3, :3], _center(T)) for n, T in poses.items()}


def aligned_errors(estimated: dict[str, tuple[np.ndarray, np.ndarray]],
                   reference: dict[str, tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Cameras as {name: (world-to-camera rotation, centre)}, aligned by a similarity of their
    centres (Umeyama): (rotation errors in degrees (N,), centre errors in the reference's units (N,),
    the reference camera spread: the largest distance of a centre from their centroid) over the
    common names, or None when fewer than 3 are common."""
    names = sorted(set(estimated) & set(reference))
    if len(names) < 3:
        return None
    src = np.array([estimated[n][1] for n in names])
    dst = np.array([reference[n][1] for n in names])
    s, R, t = umeyama(src, dst)
    spread = float(np.linalg.norm(dst - dst.mean(0), axis=1).max())
    centre = np.linalg.norm(src @ (s * R).T + t - dst, axis=1)
    rot = []
    for n in names:
        d = estimated[n][0] @ R.T @ reference[n][0].T
        rot.append(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))
    return np.array(rot), centre, spread


def pose_agreement(estimated: dict[str, np.ndarray], reference: dict[str, np.ndarray]) -> dict:
    """Rotation errors (deg) and centre errors (% of the reference camera spread) after alignment
    of world-to-camera poses (4,4)."""
    found = aligned_errors(rotations_and_centres(estimated), rotations_and_centres(reference))
    if found is None:
        return {}
    rot, centre, spread = found
    centre = centre / spread * 100
    return {"compared": len(rot), "rot_median_deg": float(np.median(rot)), "rot_max_deg": float(rot.max()),
            "centre_median_pct": float(np.median(centre)), "centre_max_pct": float(centre.max())}


def model_poses(sparse: Path) -> dict[str, np.ndarray]:
    """{image name: world-to-camera (4,4)} of the registered images of a COLMAP model."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse))
    poses = {}
    for i in rec.reg_image_ids():
        im = rec.image(i)
        T = np.eye(4)
        T[:3, :4] = im.cam_from_world().matrix()
        poses[im.name] = T
    return poses


# ----------------------------------------------------------------------------- the bench


def model_hash(sparse: Path) -> str:
    """sha256 (first 12 hex digits) of a model folder's files: equal hashes, byte-identical models."""
    h = hashlib.sha256()
    for f in sorted(sparse.iterdir()):
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


def run_scene(name: str, out: Path, conf) -> dict:
    shutil.rmtree(out, ignore_errors=True)  # time a full run, not a cache hit
    load = os.getloadavg()[0]
    start = time.perf_counter()
    summary = run_sfm(conf, scene_folder(name) / "images", out)
    total = time.perf_counter() - start
    agreement = pose_agreement(model_poses(out / "sparse"), REFERENCE[name](scene_folder(name)))
    return {"scene": name, "mode": "deterministic" if conf.deterministic else "fast", "total_s": total,
            **dataclasses.asdict(summary), "agreement": agreement, "model": model_hash(out / "sparse"),
            "load": (load, os.getloadavg()[0])}


def main() -> None:
    from rich.console import Console
    from rich.table import Table

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    parser.add_argument("--threads", type=int, default=-1)
    parser.add_argument("--max-image-size", type=int, default=3200, help="SIFT image size (sample, fox, temple)")
    parser.add_argument("--axe-max-image-size", type=int, default=1600,
                        help="SIFT image size for socketed_axe (5184 x 3456 photos)")
    parser.add_argument("--mapper", default="incremental")
    parser.add_argument("--cameras", default="auto", help="SfM --cameras: auto (the default), single or per-photo")
    parser.add_argument("--no-refine-principal-point", action="store_true", help="SfM --no-refine-principal-point")
    parser.add_argument("--modes", default="deterministic",
                        help="comma-separated: deterministic (one mapping thread, the default) and/or fast")
    parser.add_argument("--repeat", type=int, default=1, help="rounds; the modes take turns within each")
    parser.add_argument("--out", type=Path, default=None, help="keep the outputs here (default: a temp folder)")
    args = parser.parse_args()

    console = Console(width=220)
    root = args.out or Path(tempfile.mkdtemp(prefix="bench_sfm_"))
    modes = args.modes.split(",")
    rows = []
    for name in args.scenes.split(","):
        if not (scene_folder(name) / "images").is_dir():
            console.print(f"[yellow]skipping {name}: {scene_folder(name)} not found[/]")
            continue
        size = args.axe_max_image_size if name == "socketed_axe" else args.max_image_size
        for r in range(args.repeat):
            for mode in modes:
                conf = SfMConfig(max_image_size=size, mapper=args.mapper, cameras=args.cameras,
                                 refine_principal_point=not args.no_refine_principal_point, threads=args.threads,
                                 deterministic=mode == "deterministic")
                console.print(f"[bold]{name}[/] round {r + 1} {mode} (max_image_size {size}, mapper {args.mapper})")
                rows.append(run_scene(name, root / name / f"{mode}{r}", conf))

    table = Table(title=f"SfM bench: pycolmap on {platform.node()} ({platform.processor() or platform.machine()}, "
                        f"{os.cpu_count()} cores), threads {args.threads}")
    steps = ["checking images", "extracting features", "matching", f"mapping ({args.mapper})", "undistorting"]
    for col in ["scene", "mode", "registered", "points", "reproj px", *[s.split(" (")[0] + " s" for s in steps],
                "total s", "load", "model", "rot med/max °", "centre med/max %"]:
        table.add_column(col, justify="right")
    for r in rows:
        times = dict(r["times"])
        a = r["agreement"]
        table.add_row(r["scene"], r["mode"], f"{r['registered']}/{r['images']}", str(r["points"]),
                      f"{r['mean_reprojection_error']:.2f}", *[f"{times.get(s, 0):.1f}" for s in steps],
                      f"{r['total_s']:.1f}", f"{r['load'][0]:.1f}-{r['load'][1]:.1f}", r["model"],
                      f"{a['rot_median_deg']:.2f}/{a['rot_max_deg']:.2f}" if a else "-",
                      f"{a['centre_median_pct']:.2f}/{a['centre_max_pct']:.2f}" if a else "-")
    console.print(table)

    summary = Table(title="per scene and mode: medians over the rounds")
    for col in ["scene", "mode", "runs", "mapping s", "total s", "different models"]:
        summary.add_column(col, justify="right")
    for name in dict.fromkeys(r["scene"] for r in rows):
        for mode in modes:
            mine = [r for r in rows if r["scene"] == name and r["mode"] == mode]
            if mine:
                mapping = [dict(r["times"])[steps[3]] for r in mine]
                summary.add_row(name, mode, str(len(mine)), f"{statistics.median(mapping):.2f}",
                                f"{statistics.median(r['total_s'] for r in mine):.2f}",
                                str(len({r["model"] for r in mine})))
    console.print(summary)
    for r in rows:
        if r["unregistered_names"]:
            console.print(f"{r['scene']}: not registered: {', '.join(r['unregistered_names'])}")
    if args.out is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
