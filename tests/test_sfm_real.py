"""SfM on the real photo sets of ../shared/data (slow: tens of seconds to minutes each)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from mvsrecon.sfm import SfMConfig, run_sfm

pytestmark = pytest.mark.slow
BENCH = Path(__file__).resolve().parents[1] / "bench" / "sfm.py"


def _bench():
    """bench/sfm.py, for its readers of the scenes' own calibration files."""
    spec = importlib.util.spec_from_file_location("bench_sfm", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _scene(shared_dir: Path, name: str) -> Path:
    folder = shared_dir / "data" / name
    if not (folder / "images").is_dir():
        pytest.skip(f"{folder} not found")
    return folder


def test_temple_poses_match_the_ground_truth(shared_dir, tmp_path):
    folder = _scene(shared_dir, "temple_sparse_ring")
    bench = _bench()
    out = tmp_path / "out"
    assert run_sfm(SfMConfig(cameras="single", threads=2), folder / "images", out).registered == 16
    agreement = bench.pose_agreement(bench.model_poses(out / "sparse"), bench.temple_poses(folder))
    assert agreement["compared"] == 16
    # COLMAP keeps the principal point at the image centre; the true one is 18 px off (~0.7 deg)
    assert agreement["rot_median_deg"] < 1.5
    assert agreement["centre_median_pct"] < 1.0 and agreement["centre_max_pct"] < 3.0


@pytest.mark.parametrize("name, max_size, at_least", [("fox", 3200, 24), ("socketed_axe", 1600, 8)])
def test_real_photo_sets_register(shared_dir, tmp_path, name, max_size, at_least):
    folder = _scene(shared_dir, name)
    bench = _bench()
    out = tmp_path / "out"
    summary = run_sfm(SfMConfig(max_image_size=max_size, threads=2), folder / "images", out)
    assert summary.registered >= at_least and summary.mean_reprojection_error < 1.5
    agreement = bench.pose_agreement(bench.model_poses(out / "sparse"), bench.REFERENCE[name](folder))
    assert agreement["centre_median_pct"] < 2.0
