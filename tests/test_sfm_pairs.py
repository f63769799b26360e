"""Which pairs SfM matches (mvsrecon/sfm/pairs.py): retrieval on a rendered street, the cached
vocabulary, auto, sequential loop closure, spatial without GPS, the vocabulary's hash."""
from __future__ import annotations

import time

import numpy as np
import pytest

from mvsrecon.config import field_docs
from mvsrecon.errors import InputError
from mvsrecon.sfm import SfMConfig, run_sfm
from mvsrecon.sfm.config import AUTO_EXHAUSTIVE_MAX_IMAGES, hashed_config
from mvsrecon.sfm.pairs import VOCAB_TREE, plan_pairs, resolve_matcher

VIEWS = 40
THREADS = 2
# small photos and features keep the two SfM runs at ~10 s each; the bench (bench/sfm_scale.py) runs 640x480
OPTIONS = dict(threads=THREADS, max_num_features=2048)


def _rotations(sparse) -> dict[str, np.ndarray]:
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse))
    return {rec.image(i).name: np.asarray(rec.image(i).cam_from_world().rotation.matrix()) for i in rec.reg_image_ids()}


def _angle(R: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def rotation_differences(a: dict, b: dict) -> np.ndarray:
    """Per-photo angle (deg) between the rotations of two models after the best world rotation."""
    names = sorted(set(a) & set(b))
    Ra, Rb = np.stack([a[n] for n in names]), np.stack([b[n] for n in names])
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", Rb, Ra))  # chordal mean of Rb^T Ra
    Q = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    return _angle(np.einsum("nij,kj,nlk->nil", Ra, Q, Rb))


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    out = tmp_path_factory.mktemp("street") / "scene"
    run_synthetic(SyntheticConfig(views=VIEWS, width=320, height=240, kind="street"), out)
    return out


@pytest.fixture(scope="module")
def runs(street, tmp_path_factory):
    base = tmp_path_factory.mktemp("sfm")
    return {m: (run_sfm(SfMConfig(matcher=m, **OPTIONS), street / "images", base / m), base / m)
            for m in ("exhaustive", "vocabtree")}


def test_vocabtree_registers_a_street_with_fewer_pairs_and_the_same_poses(runs):
    (exh, exh_out), (voc, voc_out) = runs["exhaustive"], runs["vocabtree"]
    assert exh.matcher == "exhaustive" and exh.planned_pairs == VIEWS * (VIEWS - 1) // 2
    assert voc.matcher == "vocabtree" and voc.registered == VIEWS and exh.registered == VIEWS
    assert voc.planned_pairs < 0.75 * exh.planned_pairs, voc.planned_pairs
    diff = rotation_differences(_rotations(voc_out / "sparse"), _rotations(exh_out / "sparse"))
    assert len(diff) == VIEWS and diff.max() < 0.1, diff.max()
    assert any(step.startswith("planning pairs (vocabtree)") for step, _ in voc.times)


def test_the_vocabulary_is_built_once_and_reused(runs, tmp_path):
    _, out = runs["vocabtree"]
    tree = out / VOCAB_TREE
    stamp = tree.stat().st_mtime_ns
    conf = SfMConfig(matcher="vocabtree", **OPTIONS)
    pairs = plan_pairs(out / "database.db", conf, out)
    assert tree.stat().st_mtime_ns == stamp  # the cached tree, not a new one
    assert len(pairs) == runs["vocabtree"][0].planned_pairs and pairs == sorted(pairs)
    # the same file given as --vocab-tree: the same pairs, nothing built in the other folder
    given = plan_pairs(out / "database.db", SfMConfig(matcher="vocabtree", vocab_tree=str(tree), **OPTIONS), tmp_path)
    assert given == pairs and not (tmp_path / VOCAB_TREE).exists()
    # another seed draws other descriptors: the cache key differs and the tree is rebuilt
    plan_pairs(out / "database.db", SfMConfig(matcher="vocabtree", seed=1, **OPTIONS), tmp_path)
    assert (tmp_path / VOCAB_TREE).is_file()


def test_sequential_closes_loops_by_retrieval_when_given_a_vocabulary(runs):
    _, out = runs["vocabtree"]
    db = out / "database.db"
    plain = plan_pairs(db, SfMConfig(matcher="sequential", sequential_overlap=3, **OPTIONS), out)
    names = sorted({n for p in plain for n in p})
    index = {n: i for i, n in enumerate(names)}
    assert max(index[b] - index[a] for a, b in plain) <= 3 * 2  # overlap plus the quadratic overlap
    looped = plan_pairs(db, SfMConfig(matcher="sequential", sequential_overlap=3, vocab_tree=str(out / VOCAB_TREE),
                                      **OPTIONS), out)
    assert set(plain) < set(looped)


def test_auto_is_exhaustive_up_to_the_crossover_and_retrieval_above():
    assert resolve_matcher(SfMConfig(), AUTO_EXHAUSTIVE_MAX_IMAGES) == "exhaustive"
    assert resolve_matcher(SfMConfig(), AUTO_EXHAUSTIVE_MAX_IMAGES + 1) == "vocabtree"
    assert resolve_matcher(SfMConfig(matcher="exhaustive"), 10_000) == "exhaustive"
    assert SfMConfig().matcher == "auto"
    assert f"exhaustive up to {AUTO_EXHAUSTIVE_MAX_IMAGES} photos" in field_docs(SfMConfig)["matcher"]  # in --help


def test_spatial_without_gps_fails_before_extraction(street, tmp_path):
    start = time.perf_counter()
    with pytest.raises(InputError, match="GPS"):
        run_sfm(SfMConfig(matcher="spatial", **OPTIONS), street / "images", tmp_path / "out")
    assert time.perf_counter() - start < 10  # no SIFT of 40 photos first


def _dms(value: float) -> tuple[float, float, float]:
    d = int(value)
    m = int((value - d) * 60)
    return float(d), float(m), round(((value - d) * 60 - m) * 60, 5)


def test_spatial_matches_the_nearest_photos_by_exif_gps(street, tmp_path):
    import json

    from PIL import Image

    from mvsrecon.sfm.colmap import import_images
    from mvsrecon.sfm.intake import collect_images

    photos = tmp_path / "photos"
    photos.mkdir()
    cams = json.loads((street / "gt" / "scene.json").read_text())["cameras"][:12]
    for c in cams:  # the walk runs along x (metres): longitude at 48 deg N, 1 m = 1.343e-5 deg
        exif = Image.Exif()
        exif.get_ifd(0x8825).update({1: "N", 2: _dms(48.0), 3: "E", 4: _dms(11.0 + c["center"][0] * 1.343e-5),
                                     5: 0, 6: 520.0})
        Image.open(street / c["image"]).convert("RGB").save(photos / c["name"].replace(".png", ".jpg"), exif=exif)
    out = tmp_path / "out"
    out.mkdir()
    conf = SfMConfig(matcher="spatial", num_neighbors=3, **OPTIONS)
    import_images(out / "database.db", collect_images(photos, out), conf)  # COLMAP reads the GPS here
    pairs = plan_pairs(out / "database.db", conf, out)
    index = {c["name"].replace(".png", ".jpg"): i for i, c in enumerate(cams)}
    gaps = {(index[a], index[b]) for a, b in pairs}
    assert all(0 < j - i <= 3 for i, j in gaps), sorted(gaps)  # only the nearest photos by position ...
    assert all((i, i + 1) in gaps for i in range(len(cams) - 1))  # ... and every photo with the next


def test_a_given_vocabulary_is_hashed_by_content(tmp_path):
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"tree one")
    b.write_bytes(b"tree one")
    ha, hb = hashed_config(SfMConfig(vocab_tree=str(a))), hashed_config(SfMConfig(vocab_tree=str(b)))
    assert ha == hb and ha["vocab_tree"].startswith("sha256:")  # moved or renamed: the same input
    b.write_bytes(b"tree two")
    assert hashed_config(SfMConfig(vocab_tree=str(b))) != ha
