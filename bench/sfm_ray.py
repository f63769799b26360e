"""SfM's feature extraction and matching, local against ``--executor ray``, on one rendered scene.

A Ray head is started once on this machine (``ray start --head --num-cpus N``, outside the timed
runs); each run is a fresh ``run_sfm`` into a new folder, the local one with ``--threads N``, the
Ray one with one task per CPU of the cluster (one pycolmap thread each), taking turns for
``--repeat`` rounds. The seconds are the stage's own "extracting features" and "matching" steps
(for Ray with the driver's writes) and the whole ``run_sfm`` (for Ray with joining the cluster,
which the SfM child does once for both steps, and with mapping and undistortion, which run on the
driver either way). Each run's database rows (features, matches, two-view geometries) are
compared with the first local run's.

    python bench/sfm_ray.py                          # 16 views, 640x480, 2 CPUs, 2 rounds
    python bench/sfm_ray.py --views 24 --cpus 2 --repeat 3 --json sfm_ray.json
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import socket
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_line  # noqa: E402

from mvsrecon.sfm import SfMConfig, run_sfm  # noqa: E402
from mvsrecon.synthetic import SyntheticConfig, run_synthetic  # noqa: E402

TABLES = ("images", "keypoints", "descriptors", "matches", "two_view_geometries")


def database_rows(database: Path) -> dict[str, list]:
    con = sqlite3.connect(database)
    try:
        return {t: con.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall() for t in TABLES}
    finally:
        con.close()


def start_head(cpus: int, root: Path) -> tuple[str, subprocess.Popen]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(16))
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    head = subprocess.Popen([sys.executable, "-c", "from ray.scripts.scripts import main; main()", "start", "--block",
                             "--head", "--port", str(port), "--num-cpus", str(cpus), "--include-dashboard=false",
                             "--temp-dir", str(root / "ray")], start_new_session=True,
                            stdout=open(root / "head.log", "w"), stderr=subprocess.STDOUT)
    address = f"127.0.0.1:{port}"
    import ray

    deadline = time.time() + 90
    while True:
        try:
            ray.init(address=address, logging_level="WARNING", log_to_driver=False)
            break
        except (ConnectionError, RuntimeError):
            if time.time() > deadline:
                raise
            time.sleep(1)
    ray.shutdown()
    return address, head


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--cpus", type=int, default=2, help="local --threads, and the Ray head's CPUs")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    width, height = map(int, args.size.split("x"))
    root = Path(tempfile.mkdtemp(prefix="sfmray"))
    rows, ref = [], None
    try:
        run_synthetic(SyntheticConfig(seed=4711, views=args.views, width=width, height=height), root / "scene")
        photos = root / "scene" / "images"
        address, head = start_head(args.cpus, root)
        try:
            for r in range(args.repeat):
                for mode in ("local", "ray"):
                    out = root / f"{mode}{r}"
                    conf = SfMConfig(threads=args.cpus) if mode == "local" else \
                        SfMConfig(threads=args.cpus, executor="ray", ray_address=address)
                    load = os.getloadavg()[0]
                    t0 = time.perf_counter()
                    s = run_sfm(conf, photos, out)
                    wall = time.perf_counter() - t0
                    times = dict(s.times)
                    db = database_rows(out / "database.db")
                    ref = ref or db
                    row = {"mode": mode, "round": r, "load": load, "extract_s": times["extracting features"],
                           "match_s": times["matching"], "sfm_s": wall, "pairs": s.matched_pairs, "registered": s.registered,
                           "same_database": db == ref, "workers": len(s.workers)}
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                    shutil.rmtree(out)
        finally:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()
    finally:
        shutil.rmtree(root, ignore_errors=True)

    print(f"\n{args.views} views of {args.size}, {args.views * (args.views - 1) // 2} pairs (exhaustive), "
          f"{args.cpus} CPUs; median of {args.repeat} (each run)\n")
    print("| executor | extraction s | matching s | extraction + matching s | whole SfM s | same database as local |")
    print("|---|---|---|---|---|---|")
    for mode in ("local", "ray"):
        mine = [r for r in rows if r["mode"] == mode]
        ex, ma = [r["extract_s"] for r in mine], [r["match_s"] for r in mine]
        both = [a + b for a, b in zip(ex, ma)]

        def fmt(v):
            return f"{statistics.median(v):.2f} ({' '.join(f'{x:.2f}' for x in v)})"

        label = f"local, --threads {args.cpus}" if mode == "local" else f"ray, {args.cpus} CPUs (1 node)"
        print(f"| {label} | {fmt(ex)} | {fmt(ma)} | {fmt(both)} | {fmt([r['sfm_s'] for r in mine])} "
              f"| {all(r['same_database'] for r in mine)} |")
    print("\n" + machine_line())
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
