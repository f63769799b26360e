"""Training-set readers on tiny fake DTU / BlendedMVS folders, and wrong layouts naming what they expect."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from mvsrecon.errors import InputError, WorkspaceError
from mvsrecon.io.mvsnet import MvsnetCam, write_cam_file, write_pair_file
from mvsrecon.io.pfm import write_pfm
from mvsrecon.train.batch import load_sample
from mvsrecon.train.config import AugmentConfig, DataConfig, TrainOptions, load_config
from mvsrecon.train.datasets import BlendedTrainingSet, DTUTrainingSet, SyntheticTrainingSet, open_training_set
from mvsrecon.train.loop import train

FULL_K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]])  # for 80x64 images


def _pose(v: int) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = -0.05 * v
    return T


def make_dtu(root, views=3, scan="scan1"):
    """MVSNet layout: 80x64 images, cams and depth maps at 1/4 (20x16), as the MVSNet training set."""
    write_pair_file(root / "Cameras" / "pair.txt", [(v, [(u, 1.0) for u in range(views) if u != v])
                                                    for v in range(views)])
    quarter = FULL_K.copy()
    quarter[:2] /= 4
    for v in range(views):
        write_cam_file(root / "Cameras" / "train" / f"{v:08d}_cam.txt",
                       MvsnetCam(T=_pose(v), K=quarter, depth_min=425.0, depth_interval=2.5))
        img_dir = root / "Rectified" / f"{scan}_train"
        img_dir.mkdir(parents=True, exist_ok=True)
        for light in range(7):
            img = np.full((64, 80, 3), 10 * light + v, np.uint8)
            cv2.imwrite(str(img_dir / f"rect_{v + 1:03d}_{light}_r5000.png"), img)
        depth = np.full((16, 20), 500.0 + v, np.float32)
        depth[:4, :4] = 0.0
        write_pfm(root / "Depths" / f"{scan}_train" / f"depth_map_{v:04d}.pfm", depth)
        visual = np.full((16, 20), 255, np.uint8)
        visual[-4:, -4:] = 0
        cv2.imwrite(str(root / "Depths" / f"{scan}_train" / f"depth_visual_{v:04d}.png"), visual)
    return root


def make_blended(root, scan="5a3ca9cb270f0e3f14d0eddb", views=3, nested=False):
    base = root / scan / scan / scan if nested else root / scan
    pairs = [(0, [(1, 1.0), (2, 0.5)]), (1, [(0, 1.0)]), (2, [])]  # view 2 has no source: no sample
    write_pair_file(base / "cams" / "pair.txt", pairs[:views])
    for v in range(views):
        write_cam_file(base / "cams" / f"{v:08d}_cam.txt",
                       MvsnetCam(T=_pose(v), K=FULL_K, depth_min=1.0, depth_interval=0.01, depth_num=128,
                                 depth_max=2.27))
        (base / "blended_images").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(base / "blended_images" / f"{v:08d}.jpg"), np.full((64, 80, 3), 100 + v, np.uint8))
        depth = np.full((64, 80), 1.5, np.float32)
        depth[10:20, 10:20] = 0.0
        write_pfm(base / "rendered_depth_maps" / f"{v:08d}.pfm", depth)
    return root


def test_dtu_reader_scales_quarter_cams_and_upsamples_depth(tmp_path):
    ds = DTUTrainingSet(make_dtu(tmp_path / "dtu"))
    assert len(ds) == 3 * 7 and {s.light for s in ds.samples} == set(range(7))
    assert ds.cam_scale == 4.0 and ds.cam_dir.name == "train"
    ref = ds.samples[7 * 1 + 3]  # view 1, light 3
    assert (ref.ref, ref.light, ref.sources) == (1, 3, (0, 2))
    vd = ds.read_view(ref, 1, with_depth=True)
    assert vd.image.shape == (64, 80, 3) and int(vd.image[0, 0, 0]) == 31
    np.testing.assert_allclose(vd.K, FULL_K)
    assert vd.depth.shape == (64, 80) and vd.depth[30, 30] == 501.0
    assert not vd.mask[0, 0] and not vd.mask[-1, -1] and vd.mask[30, 30]  # depth 0 / visual mask 0
    near, far = ds.depth_range(ref)
    assert near == 425.0 and far == pytest.approx(425.0 + 191 * 2.5 * 1.06)
    assert len(DTUTrainingSet(tmp_path / "dtu", lights=[3])) == 3


def test_dtu_sample_is_cropped_to_the_batch_size_with_consistent_outputs(tmp_path):
    ds = open_training_set("dtu", make_dtu(tmp_path / "dtu"), lights=[0])
    rng = np.random.default_rng(0)
    s = load_sample(ds, ds.samples[0], (64, 64), rng, DataConfig(kind="dtu", root="x", num_src=4),
                    AugmentConfig(enabled=False))
    assert s["imgs"].shape == (5, 3, 64, 64) and s["proj"].shape == (5, 2, 4, 4)
    assert s["depth"].shape == (64, 64) and s["mask"].dtype == bool and s["mask"].any()
    assert not (s["mask"] & (s["depth"] <= 0)).any()
    # 4 sources from the 2 listed ones: repeated, never the reference
    mean_per_view = s["imgs"][:, 0].mean(axis=(1, 2)) * 0.229 + 0.485
    assert np.allclose(mean_per_view * 255, [0, 1, 2, 1, 2], atol=0.01) or \
        np.allclose(mean_per_view * 255, [0, 2, 1, 2, 1], atol=0.01)
    # K follows the crop: principal point moved by the crop offset (no resize: 64 fits 64x80)
    cx = s["proj"][0, 1, 0, 2]
    assert 40.0 - 16.0 <= cx <= 40.0 and float(cx).is_integer()
    assert s["depth_range"][0] == 425.0


def test_blended_reader_low_res_and_raw_layouts(tmp_path):
    ds = BlendedTrainingSet(make_blended(tmp_path / "bl"))
    assert [(s.ref, s.sources) for s in ds.samples] == [(0, (1, 2)), (1, (0,))]
    vd = ds.read_view(ds.samples[0], 0, with_depth=True)
    assert vd.image.shape == (64, 80, 3) and not vd.mask[15, 15] and vd.mask[40, 40]
    near, far = ds.depth_range(ds.samples[0])
    assert near == 1.0 and far == pytest.approx(1.0 + 191 * (128 * 0.01 / 192) * 1.06)
    raw = BlendedTrainingSet(make_blended(tmp_path / "raw", scan="abc", nested=True))
    assert len(raw) == 2 and raw.bases["abc"] == tmp_path / "raw" / "abc" / "abc" / "abc"


def test_scan_lists_from_names_or_files(tmp_path):
    root = make_blended(tmp_path / "bl", scan="s1")
    make_blended(root, scan="s2")
    (root / "train.txt").write_text("s2\n")
    assert {s.scene for s in BlendedTrainingSet(root).samples} == {"s1", "s2"}
    assert {s.scene for s in BlendedTrainingSet(root, scans="train.txt").samples} == {"s2"}
    with pytest.raises(WorkspaceError, match="'s3'"):
        BlendedTrainingSet(root, scans=["s3"])
    with pytest.raises(InputError, match="scan list file not found"):
        BlendedTrainingSet(root, scans="missing.txt")


def test_wrong_layouts_name_what_was_expected(tmp_path):
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(WorkspaceError) as e:
        open_training_set("dtu", tmp_path)
    assert "not a DTU training folder" in str(e.value) and "Cameras/pair.txt" in str(e.value)
    assert "Rectified/<scan>_train" in e.value.fix and "Depths/<scan>_train/depth_map_0000.pfm" in e.value.fix
    with pytest.raises(WorkspaceError) as e:
        open_training_set("blended", tmp_path)
    assert "blended_images" in e.value.fix and "rendered_depth_maps" in e.value.fix
    with pytest.raises(WorkspaceError, match="gt/scene.json"):
        SyntheticTrainingSet(tmp_path)
    with pytest.raises(InputError, match="dataset folder not found"):
        open_training_set("dtu", tmp_path / "nope")
    # DTU with cams but no depth maps
    dtu = make_dtu(tmp_path / "dtu")
    for f in (dtu / "Depths" / "scan1_train").glob("*.pfm"):
        f.unlink()
    with pytest.raises(WorkspaceError, match="no depth maps for scan 'scan1'"):
        open_training_set("dtu", dtu)


def test_dtu_depth_maps_must_align_with_the_images(tmp_path):
    """Full-resolution (4:3) images with only the cropped 640x512-style (5:4) depth maps: refused, not misused."""
    from mvsrecon.errors import FormatError

    dtu = make_dtu(tmp_path / "dtu")
    for f in (dtu / "Depths" / "scan1_train").glob("depth_map_*.pfm"):
        write_pfm(f, np.ones((15, 20), np.float32))
    with pytest.raises(FormatError, match="no depth maps of scan 'scan1' match its 80x64 images"):
        open_training_set("dtu", dtu)
    write_pfm(dtu / "Depths_raw" / "scan1" / "depth_map_0000.pfm", np.ones((64, 80), np.float32))
    assert open_training_set("dtu", dtu).depth_dirs["scan1"] == dtu / "Depths_raw" / "scan1"


def test_train_on_a_wrong_layout_fails_before_creating_the_run(tmp_path):
    conf = load_config("synthetic", {"data.root": str(tmp_path), "data.kind": "blended"})
    with pytest.raises(WorkspaceError, match="not a BlendedMVS training folder"):
        train(conf, tmp_path / "run", options=TrainOptions())
    assert not (tmp_path / "run").exists()


def test_resize_nearest_takes_the_nearest_pixel_centre():
    from mvsrecon.train.crop import resize_nearest

    a = np.arange(24).reshape(4, 6)
    # rows floor((i + 0.5) 4 / 3) = 0, 2, 3; columns floor((j + 0.5) 6 / 4) = 0, 2, 3, 5
    expected = np.array([[0, 2, 3, 5], [12, 14, 15, 17], [18, 20, 21, 23]])
    np.testing.assert_array_equal(resize_nearest(a, (3, 4)), expected)
    np.testing.assert_array_equal(resize_nearest(a, (8, 12))[::2, ::2], a)  # doubling repeats each pixel
    assert resize_nearest(np.ones((4, 6, 2), bool), (3, 4)).shape == (3, 4, 2)
