"""Same photos and options, same bytes: the SfM model, depth maps and fused cloud are identical
run after run, in different output folders."""
from __future__ import annotations

import hashlib
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from mvsrecon.sfm import SfMConfig, run_sfm
from mvsrecon.sfm.colmap import extract_features, imported_names
from mvsrecon.sfm.intake import ImageSet, collect_images
from mvsrecon.synthetic import SyntheticConfig, run_synthetic

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
TABLES = ("cameras", "rigs", "frames", "frame_data", "images", "keypoints", "descriptors", "matches",
          "two_view_geometries")


def mvsrecon(*args) -> None:
    r = subprocess.run([sys.executable, "-m", "cli.main", *map(str, args)], capture_output=True, text=True, env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]


def data_digests(folder: Path) -> dict[str, str]:
    """sha256 of every output file under ``folder`` but the ones that record where and when
    (markers, view records, scene.json with its absolute paths, logs) and the database, whose
    file layout follows the order threads wrote its rows (:func:`database_rows` compares it)."""
    digests = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if p.is_file() and p.suffix != ".json" and rel.parts[0] != "logs" and p.name != "database.db":
            digests[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return digests


def database_rows(database: Path) -> dict[str, list]:
    con = sqlite3.connect(database)
    try:
        return {t: con.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall() for t in TABLES}
    finally:
        con.close()


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=0, views=8, width=320, height=240), out)
    return out / "images"


def test_photos_are_imported_in_name_order_and_a_database_of_other_photos_is_rebuilt(photos, tmp_path):
    import pycolmap
    from PIL import Image

    folder = tmp_path / "photos"
    shutil.copytree(photos, folder)
    with Image.open(folder / "0000.png") as img:  # the first photo takes longest to extract: it finishes last
        img.resize((img.width * 4, img.height * 4), Image.Resampling.BICUBIC).save(folder / "0000.png")
    images = collect_images(folder, tmp_path)
    db = tmp_path / "database.db"
    conf = SfMConfig(threads=2, max_num_features=500)
    some = ImageSet(source=folder, folder=folder, names=images.names[::2], sizes=images.sizes)
    extract_features(db, some, conf)
    assert imported_names(db) == images.names[::2]
    extract_features(db, images, conf)  # photos added: rebuilt
    assert imported_names(db) == images.names  # image k is the k-th name, whatever thread finished first
    d = pycolmap.Database.open(str(db))
    try:
        assert all(d.num_keypoints_for_image(i) > 0 for i in range(1, 9))
        assert [(c.camera_id, c.width) for c in sorted(d.read_all_cameras(), key=lambda c: c.camera_id)] == \
            [(1, 1280)] + [(i, 320) for i in range(2, 9)]
    finally:
        d.close()
    assert not (tmp_path / ".database.import.db").exists()


def test_a_photo_colmap_cannot_read_is_named(photos, tmp_path):
    from mvsrecon.errors import SfMError

    images = collect_images(photos, tmp_path)
    images.names.insert(1, "0000b.png")  # in the list, not on disk: COLMAP's reader fails on it
    with pytest.raises(SfMError, match=r"could not read 1 photo\(s\): 0000b.png"):
        extract_features(tmp_path / "database.db", images, SfMConfig(threads=2))
    assert not (tmp_path / "database.db").exists()


def test_sfm_twice_gives_the_same_model(photos, tmp_path):
    runs = [tmp_path / "a", tmp_path / "b"]
    for out in runs:  # two threads: extraction, matching and undistortion run in parallel
        run_sfm(SfMConfig(threads=2), photos, out)
    a, b = (data_digests(out) for out in runs)
    assert a == b
    assert {"sparse/points3D.bin", "dense/sparse/images.bin", "dense/images/0007.png"} <= set(a)
    assert database_rows(runs[0] / "database.db") == database_rows(runs[1] / "database.db")


def test_the_fast_option_is_not_part_of_the_config_and_maps_on_every_thread():
    from mvsrecon.sfm.config import hashed_config

    assert SfMConfig(threads=2).mapping_threads == 1
    assert SfMConfig(threads=2, deterministic=False).mapping_threads == 2
    assert hashed_config(SfMConfig(deterministic=False)) == hashed_config(SfMConfig())


def test_infer_and_fuse_twice_give_the_same_bytes(tmp_path, capsys):
    from cli.main import main

    scene = tmp_path / "scene"
    run_synthetic(SyntheticConfig(seed=2, views=6, width=160, height=120), scene)
    runs = [tmp_path / "a", tmp_path / "b"]
    for out in runs:  # all cores: the plane-sweep and fusion kernels run in parallel
        main(["infer", str(scene), "--out", str(out), "--num-src", "3", "--estimator", "planesweep"])
        main(["fuse", str(out)])
        assert "points written" in capsys.readouterr().out
    a, b = (data_digests(out) for out in runs)
    assert a == b
    assert {"fusion/fused.ply", "fusion/fused.ply.vis", "depth/0005.png.pfm", "confidence/0005.png.pfm"} <= set(a)


@pytest.mark.slow
def test_run_twice_on_the_sample_gives_the_same_cloud(tmp_path):
    runs = [tmp_path / "a", tmp_path / "b"]
    for out in runs:
        mvsrecon("run", ROOT / "sample_scenes" / "objects" / "images", out)
    a, b = (data_digests(out) for out in runs)
    print("fused.ply sha256", a["fused.ply"])
    assert a == b and "sparse/images.bin" in a and "dense/depth/0011.png.pfm" in a
    assert database_rows(runs[0] / "database.db") == database_rows(runs[1] / "database.db")
    shutil.rmtree(tmp_path)
