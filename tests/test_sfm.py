"""The SfM stage on synthetic scenes: poses, depth ranges, caching, resume and bad inputs."""
from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from mvsrecon.errors import InputError, SfMError, StageConfigError
from mvsrecon.geometry.align import umeyama
from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.scene.stage import run_prepare
from mvsrecon.sfm import SfMConfig, run_sfm
from mvsrecon.sfm.colmap import (build_model, extract_features, import_images, match_features, read_database_report,
                                 undistort, write_model)
from mvsrecon.sfm.intake import ImageSet, collect_images
from mvsrecon.stage import read_marker

THREADS = 2


def pose_errors(est_views, gt_views) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, rotation errors in degrees (N,), centre errors (N,) in GT units) after alignment."""
    gt = {v.name: v for v in gt_views}
    names = [v.name for v in est_views]
    src = np.array([v.center for v in est_views])
    dst = np.array([gt[n].center for n in names])
    s, R, t = umeyama(src, dst)
    centre_err = np.linalg.norm(src @ (s * R).T + t - dst, axis=1)
    rot_err = []
    for v in est_views:
        d = v.R @ R.T @ gt[v.name].R.T  # identity when the aligned rotation is exact
        rot_err.append(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))
    return s, np.array(rot_err), centre_err


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=0, views=10, width=320, height=240), out)
    return out


@pytest.fixture(scope="module")
def sfm_out(synthetic, tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm") / "out"
    run_sfm(SfMConfig(threads=THREADS), synthetic / "images", out)
    return out


def test_sfm_recovers_the_true_poses(synthetic, sfm_out):
    from mvsrecon.scene.importer import import_workspace

    extent = json.loads((synthetic / "gt" / "scene.json").read_text())["extent"]
    gt = import_workspace(synthetic)
    est = import_workspace(sfm_out)
    assert len(est.views) == 10
    _, rot, centre = pose_errors(est.views, gt.views)
    assert rot.max() < 1.0, rot
    assert centre.max() < 0.01 * extent, centre / extent


def test_layout_marker_and_summary(sfm_out):
    assert (sfm_out / "database.db").is_file()
    assert all((sfm_out / "sparse" / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D"))
    for sub in ("images", "sparse", "stereo"):
        assert (sfm_out / "dense" / sub).is_dir()
    assert len(list((sfm_out / "dense" / "images").iterdir())) == 10
    marker = read_marker(sfm_out)
    assert marker["complete"] and marker["stage"] == "sfm" and marker["version"]
    assert "threads" not in marker["config"] and marker["config"]["camera_model"] == "SIMPLE_RADIAL"
    summary = marker["summary"]
    assert summary["registered"] == summary["images"] == 10 and summary["unregistered_names"] == []
    assert summary["points"] > 500 and 0 < summary["mean_reprojection_error"] < 1.0
    assert [s for s, _ in summary["times"]] == ["checking images", "extracting features",
                                                "planning pairs (exhaustive)", "matching",
                                                "mapping (incremental)", "undistorting"]
    assert summary["matcher"] == "exhaustive" and summary["planned_pairs"] == 45  # auto: 10 photos
    # --cameras auto: ten renders of one size without EXIF share one camera, and the summary says so
    assert summary["cameras"] == 1 and summary["refined_principal_points"] == 1
    assert any("share one camera (--cameras auto)" in h for h in summary["hints"])
    assert not list(sfm_out.glob(".*tmp*")) and not (sfm_out / ".mapping").exists()
    assert summary["versions"]["pycolmap"] and "COLMAP" in summary["versions"]["colmap"]


def test_depth_ranges_contain_the_true_depths(synthetic, sfm_out, tmp_path):
    from mvsrecon.scene.mvsnet import load_mvsnet_scene
    from mvsrecon.io.pfm import read_pfm
    from mvsrecon.scene.importer import import_workspace

    out = tmp_path / "mvsnet"
    ranges = run_prepare(PrepareConfig(), sfm_out, out).views
    assert ranges == read_marker(out)["summary"]["views"]
    scene = load_mvsnet_scene(out)
    scale, _, _ = pose_errors(scene.views, import_workspace(synthetic).views)
    assert [r["name"] for r in ranges] == [v.name for v in scene.views]
    for v in scene.views:
        depth = read_pfm(synthetic / "gt" / "depth" / f"{v.name}.pfm")
        depth = depth[depth > 0]
        near, far = (scale * d for d in v.depth_range)  # depth ratios survive the similarity
        inside = np.mean((depth >= near) & (depth <= far))
        assert inside >= 0.99, (v.name, inside)
        assert far - near <= 2.0 * (depth.max() - depth.min()), v.name
        assert 0 < len(v.sources) <= 9


def test_same_config_skips_changed_config_is_refused(synthetic, sfm_out):
    stamp = (sfm_out / "stage.json").stat().st_mtime_ns
    events = []
    skipped = run_sfm(SfMConfig(threads=1), synthetic / "images", sfm_out, progress=events.append)  # threads
    assert (sfm_out / "stage.json").stat().st_mtime_ns == stamp and [e.status for e in events] == ["skipped"]
    assert dataclasses.asdict(skipped) == read_marker(sfm_out)["summary"]  # a skipped stage returns its marker's
    with pytest.raises(StageConfigError) as e:
        run_sfm(SfMConfig(camera_model="PINHOLE", max_num_features=4000), synthetic / "images", sfm_out)
    text = str(e.value)
    assert "--camera-model" in text and "--max-num-features" in text and "pass --overwrite" in text


def test_extraction_resumes_without_recomputing(synthetic, tmp_path):
    import sqlite3

    import pycolmap
    from PIL import Image

    images = tmp_path / "images"
    shutil.copytree(synthetic / "images", images)
    full = collect_images(images, tmp_path)
    db = tmp_path / "database.db"
    conf = SfMConfig(threads=THREADS)
    extract_features(db, full, conf)

    def keypoints(name):
        d = pycolmap.Database.open(str(db))
        try:
            return d.read_keypoints(d.read_image_with_name(name).image_id)
        finally:
            d.close()

    def ids():
        d = pycolmap.Database.open(str(db))
        try:
            return {im.name: im.image_id for im in d.read_all_images()}
        finally:
            d.close()

    before, ids_before = keypoints(full.names[0]), ids()
    con = sqlite3.connect(db)
    with con:  # as a killed extraction leaves it: every photo imported, the last three without features
        for table in ("keypoints", "descriptors"):
            con.execute(f"DELETE FROM {table} WHERE image_id > 7")
    con.close()
    # change the first photo on disk: were it re-extracted, its keypoints would change
    Image.open(images / full.names[0]).transpose(Image.Transpose.FLIP_LEFT_RIGHT).save(images / full.names[0])
    extract_features(db, full, conf)
    assert np.array_equal(keypoints(full.names[0]), before)
    assert len(keypoints(full.names[-1])) > 100
    assert ids() == ids_before and set(read_database_report(db).num_features) == set(full.names)


def _ctrl_c_when(step: str, after: float, events: list):
    """A progress callback that records the events and delivers a Ctrl-C (KeyboardInterrupt)
    ``after`` seconds into the stage's step ``step``."""
    import signal

    def ctrl_c(*_):
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        raise KeyboardInterrupt

    def progress(event):
        events.append(event)
        if event.kind == "step" and event.name == step and event.status == "begin":
            signal.signal(signal.SIGALRM, ctrl_c)
            signal.setitimer(signal.ITIMER_REAL, after)

    return progress


def test_ctrl_c_during_extraction_then_a_rerun_resumes(synthetic, tmp_path):
    import pycolmap

    images = tmp_path / "images"
    shutil.copytree(synthetic / "images", images)
    (images / "notes.txt").write_text("not a photo")
    (images / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 definitely not a jpeg")
    shutil.copy(images / "0003.png", images / "0003_copy.png")
    (images / "raw").mkdir()
    out = tmp_path / "out"
    conf = SfMConfig(threads=1, max_image_size=-1, max_num_features=20000)

    events = []
    with pytest.raises(KeyboardInterrupt):
        run_sfm(conf, images, out, progress=_ctrl_c_when("extracting features", 0.6, events))
    assert (events[-1].kind, events[-1].name, events[-1].status) == ("step", "extracting features", "interrupted")
    marker = read_marker(out)
    assert marker is not None and marker["complete"] is False
    assert not (out / "sparse").exists() and not (out / "dense").exists()
    d = pycolmap.Database.open(str(out / "database.db"))
    extracted = [im.name for im in d.read_all_images() if d.exists_descriptors(im.image_id)]
    d.close()
    assert len(extracted) < 10, "the interrupt came too late to test anything"
    (out / "dense").mkdir()  # a stale, half-written output must not survive the rerun
    (out / "dense" / "junk").write_text("x")

    events = []
    summary = run_sfm(conf, images, out, progress=events.append)  # repairs the killed extraction's database
    assert read_marker(out)["complete"] is True and not (out / "dense" / "junk").exists()
    log = "".join(p.read_text(errors="replace") for p in (out / "logs").glob("colmap.log*"))
    assert log.count("IMAGE_EXISTS") == len(extracted)  # finished images were not recomputed
    assert summary.registered == 10 and summary.files == 13
    assert {s["name"] for s in summary.skipped} == {"notes.txt", "broken.jpg"}
    assert summary.duplicates == [{"name": "0003_copy.png", "identical_to": "0003.png"}]
    assert [e.name for e in events if e.kind == "message" and e.status == "warning"] == summary.warnings
    counted = [e for e in events if e.kind == "step" and e.name == "checking images"]
    assert [(e.status, e.done) for e in counted] == [("begin", 0)] + [("running", i) for i in range(1, 13)] + \
        [("end", 12)] and counted[0].total == 12  # every image-suffixed file, broken ones too
    assert [e.name for e in events if e.kind == "step" and e.status == "end"] == [s for s, _ in summary.times]
    assert (events[-1].kind, events[-1].info["summary"]) == ("end", summary)
    warnings = "\n".join(summary.warnings)
    assert "broken.jpg" in warnings and "0003_copy.png: identical to 0003.png" in warnings
    assert "1 file(s) that are not photos mvsrecon reads: notes.txt" in warnings
    assert "sub-folders are not searched for photos: raw" in warnings


def test_ctrl_c_during_matching_leaves_a_resumable_folder(synthetic, tmp_path):
    out = tmp_path / "out"
    conf = SfMConfig(threads=1)
    with pytest.raises(KeyboardInterrupt):
        run_sfm(conf, synthetic / "images", out, progress=_ctrl_c_when("matching", 0.05, []))
    assert read_marker(out)["complete"] is False and not (out / "sparse").exists()
    assert run_sfm(conf, synthetic / "images", out).registered == 10


def test_collect_images_notes_every_bad_file(synthetic, tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for name in ("0000.png", "0001.png"):
        shutil.copy(synthetic / "images" / name, folder / name)
    shutil.copy(folder / "0000.png", folder / "again.png")
    (folder / "readme.md").write_text("# photos")
    from PIL import Image

    Image.open(folder / "0001.png").convert("RGB").save(folder / "cut.jpg", quality=90)
    data = (folder / "cut.jpg").read_bytes()
    (folder / "cut.jpg").write_bytes(data[: len(data) // 2])  # a truncated JPEG
    found = collect_images(folder, tmp_path)
    assert found.names == ["0000.png", "0001.png"]
    reasons = dict(found.skipped)
    assert reasons["readme.md"] == "not an image file"
    assert "truncated" in reasons["cut.jpg"]
    assert found.duplicates == [("again.png", "0000.png")]


def test_exif_rotated_photos_are_written_upright(synthetic, tmp_path):
    from PIL import Image

    folder = tmp_path / "photos"
    folder.mkdir()
    for name in ("0000.png", "0001.png"):
        Image.open(synthetic / "images" / name).convert("RGB").save(folder / name.replace(".png", ".jpg"))
    with Image.open(folder / "0001.jpg") as img:
        exif = img.getexif()
        exif[0x0112] = 6  # rotate 90 degrees when displayed
        img.save(folder / "0001.jpg", exif=exif.tobytes(), quality=95)
    found = collect_images(folder, tmp_path / "work")
    assert found.rotated == ["0001.jpg"] and found.folder == tmp_path / "work" / "images_upright"
    with Image.open(found.folder / "0001.jpg") as img:
        assert img.size == (240, 320) and img.getexif().get(0x0112, 1) == 1
    assert found.sizes["0001.jpg"] == (240, 320)


def test_bad_inputs_are_clear_errors(tmp_path, synthetic):
    conf = SfMConfig(threads=THREADS)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no images"):
        run_sfm(conf, empty, tmp_path / "o1")
    with pytest.raises(InputError, match="not found"):
        run_sfm(conf, tmp_path / "missing", tmp_path / "o1")
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(synthetic / "images" / "0000.png", one)
    with pytest.raises(InputError, match="at least 2"):
        run_sfm(conf, one, tmp_path / "o2")
    with pytest.raises(InputError, match="SIMPLE_RADIAL"):
        run_sfm(SfMConfig(camera_model="FISHY"), one, tmp_path / "o3")
    with pytest.raises(InputError, match="f, cx, cy, k"):
        SfMConfig(camera_params="1,2").validate()
    with pytest.raises(InputError, match="vocabtree"):
        SfMConfig(matcher="bagofwords").validate()


def test_single_camera_needs_one_image_size(synthetic, tmp_path):
    from PIL import Image

    folder = tmp_path / "photos"
    folder.mkdir()
    shutil.copy(synthetic / "images" / "0000.png", folder)
    Image.open(synthetic / "images" / "0001.png").resize((160, 120)).save(folder / "small.png")
    with pytest.raises(InputError, match="one size"):
        run_sfm(SfMConfig(cameras="single", threads=THREADS), folder, tmp_path / "out")


def test_photos_that_do_not_overlap(tmp_path):
    from PIL import Image

    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):  # unrelated random textures: features everywhere, no true match
        small = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
        Image.fromarray(small).resize((160, 120), Image.Resampling.BICUBIC).save(folder / f"{i}.png")
    with pytest.raises(SfMError) as e:
        run_sfm(SfMConfig(threads=THREADS), folder, tmp_path / "out")
    text = str(e.value)
    assert "no 3D model could be built from the 4 photos" in text and "registered images: none" in text
    assert "overlap" in text  # the fix
    assert read_marker(tmp_path / "out")["complete"] is False and not (tmp_path / "out" / "sparse").exists()


def test_cli_reports_errors_without_traceback(tmp_path):
    (tmp_path / "empty").mkdir()
    r = subprocess.run([sys.executable, "-m", "cli.main", "sfm", str(tmp_path / "empty"), str(tmp_path / "out")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr + r.stdout
    assert "no images in the folder" in r.stderr and "fix: put the photos directly in this folder" in r.stderr
    r = subprocess.run([sys.executable, "-m", "cli.main", "prepare", str(tmp_path / "empty")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not a workspace" in r.stderr and "Traceback" not in r.stderr
    assert "run `mvsrecon sfm` on" in r.stderr  # the fix


def test_prepare_stage_caches_and_refuses_a_changed_config(sfm_out, tmp_path):
    out = tmp_path / "mvsnet"
    events = []
    first = run_prepare(PrepareConfig(), sfm_out, out, progress=events.append)
    assert [e.name for e in events if e.kind == "step" and e.status == "end"] == [s for s, _ in first.times]
    assert (events[-1].kind, events[-1].status, events[-1].info["summary"]) == ("end", "done", first)
    stamp = (out / "stage.json").stat().st_mtime_ns
    events.clear()
    assert dataclasses.asdict(run_prepare(PrepareConfig(), sfm_out, out, progress=events.append)) == \
        read_marker(out)["summary"]
    assert (out / "stage.json").stat().st_mtime_ns == stamp and [e.status for e in events] == ["skipped"]
    with pytest.raises(StageConfigError, match="--num-src"):
        run_prepare(PrepareConfig(num_src=3), sfm_out, out)
    views = run_prepare(PrepareConfig(num_src=3), sfm_out, out, overwrite=True).views
    assert len(views) == 10 and all(1 <= len(v["sources"]) <= 3 for v in views)
    assert all(v["range_from"] == "own points" and v["near"] < v["far"] for v in views)
    with pytest.raises(InputError, match="cannot be written into the workspace"):
        run_prepare(PrepareConfig(), out, out)


def test_global_mapper_on_the_same_matches(synthetic, sfm_out, tmp_path):
    from mvsrecon.scene.importer import import_workspace

    shutil.copy(sfm_out / "database.db", tmp_path / "database.db")
    result = build_model(tmp_path / "database.db", synthetic / "images", tmp_path / "map",
                         SfMConfig(mapper="global", threads=THREADS), num_images=10)
    rec = result.reconstruction
    assert rec.num_reg_images() == 10 and result.attempts[0]["mapper"] == "global"
    write_model(rec, tmp_path / "sparse")
    est = import_workspace(undistort(tmp_path / "sparse", synthetic / "images", tmp_path / "dense"))
    extent = json.loads((synthetic / "gt" / "scene.json").read_text())["extent"]
    _, rot, centre = pose_errors(est.views, import_workspace(synthetic).views)
    assert rot.max() < 1.0 and centre.max() < 0.01 * extent


def test_cli_sfm_prints_the_summary(synthetic, sfm_out, capsys):
    from cli.main import main

    main(["sfm", str(synthetic / "images"), str(sfm_out), "--threads", "1", "--num-src", "4"])
    text = capsys.readouterr().out
    assert "structure from motion" in text and "10 / 10" in text and "scene preparation" in text
    assert (sfm_out / "mvsnet" / "pair.txt").is_file()
    assert all(len(v["sources"]) <= 4 for v in read_marker(sfm_out / "mvsnet")["summary"]["views"])


def test_exif_focal_length_becomes_the_prior(synthetic, tmp_path):
    import pycolmap
    from PIL import Image

    folder = tmp_path / "photos"
    folder.mkdir()
    for name in ("0000.png", "0001.png"):
        exif = Image.Exif()
        exif[0x010F], exif[0x0110] = "Canon", "Canon EOS 600D"  # make, model
        exif.get_ifd(0x8769)[0xA405] = 28  # focal length in 35 mm film: 28 mm
        Image.open(synthetic / "images" / name).convert("RGB").save(
            folder / name.replace(".png", ".jpg"), exif=exif.tobytes(), quality=95)
    found = collect_images(folder, tmp_path)
    db = tmp_path / "database.db"
    extract_features(db, found, SfMConfig(threads=THREADS))
    report = read_database_report(db)
    assert report.cameras_with_prior == report.num_cameras >= 1
    d = pycolmap.Database.open(str(db))
    focal = d.read_all_cameras()[0].params[0]
    d.close()
    assert focal == pytest.approx(28 / np.hypot(36, 24) * np.hypot(320, 240), rel=1e-3)  # diagonal FOV


def test_cameras_per_photo_and_exif_keep_cameras_apart(synthetic, tmp_path):
    from PIL import Image

    found = collect_images(synthetic / "images", tmp_path)
    for cameras, expected in (("per-photo", 10), ("single", 1), ("auto", 1)):
        db = tmp_path / f"{cameras}.db"
        import_images(db, found, SfMConfig(cameras=cameras))
        assert read_database_report(db).num_cameras == expected, cameras
    folder = tmp_path / "zoom"  # EXIF tells them apart: two focal lengths, two cameras
    folder.mkdir()
    for name, focal in (("0000.png", 28), ("0001.png", 28), ("0002.png", 50)):
        exif = Image.Exif()
        exif[0x010F], exif[0x0110] = "Canon", "Canon EOS 600D"
        exif.get_ifd(0x8769)[0xA405] = focal
        Image.open(synthetic / "images" / name).convert("RGB").save(
            folder / name.replace(".png", ".jpg"), exif=exif.tobytes(), quality=95)
    db = tmp_path / "zoom.db"
    import_images(db, collect_images(folder, tmp_path / "z"), SfMConfig())
    assert read_database_report(db).num_cameras == 2


def test_sequential_matcher_matches_only_nearby_frames(sfm_out, tmp_path):
    import pycolmap

    db = tmp_path / "database.db"
    shutil.copy(sfm_out / "database.db", db)
    d = pycolmap.Database.open(str(db))
    d.clear_matches()
    d.clear_two_view_geometries()
    d.close()
    match_features(db, SfMConfig(matcher="sequential", sequential_overlap=2, threads=THREADS))
    pairs = read_database_report(db).verified_pairs
    order = {f"{i:04d}.png": i for i in range(10)}
    gaps = {abs(order[a] - order[b]) for a, b, _ in pairs}
    assert gaps == {1, 2}, gaps  # overlap 2 (quadratic overlap adds i + 2^k, k < 2: the same)


def test_cli_ctrl_c_exits_130_with_a_resume_note(synthetic, tmp_path):
    import os
    import signal
    import time

    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "sfm", str(synthetic / "images"), str(out),
                             "--threads", "1", "--max-image-size", "-1", "--max-num-features", "20000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    while not (out / "database.db").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted (rerun the same command to resume)" in err and "Traceback" not in err
    assert read_marker(out)["complete"] is False


def test_a_run_that_failed_on_too_few_photos_reruns_once_photos_are_added(synthetic, tmp_path):
    folder, out = tmp_path / "photos", tmp_path / "out"
    folder.mkdir()
    names = sorted(p.name for p in (synthetic / "images").iterdir())
    shutil.copy(synthetic / "images" / names[0], folder)
    with pytest.raises((InputError, SfMError)):
        run_sfm(SfMConfig(threads=THREADS), folder, out)
    for n in names[1:]:  # the user adds photos as the error told them
        shutil.copy(synthetic / "images" / n, folder)
    summary = run_sfm(SfMConfig(threads=THREADS), folder, out)  # no --overwrite needed
    assert summary.registered == len(names) and read_marker(out)["complete"]


def test_the_principal_point_of_a_shared_camera_is_refined(tmp_path):
    """Photos cropped off-centre (the true principal point 12 px left of the image centre): the
    final bundle adjustment finds it, and the poses are closer to the truth than with it held."""
    import pycolmap
    from PIL import Image

    from mvsrecon.scene.importer import import_workspace
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    scene = tmp_path / "scene"
    run_synthetic(SyntheticConfig(seed=1, views=12, width=344, height=240), scene)
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in sorted((scene / "images").iterdir()):
        Image.open(p).crop((24, 0, 344, 240)).save(photos / p.name)
    gt = import_workspace(scene).views
    errors = {}
    for refine in (True, False):
        out = tmp_path / f"sfm_{refine}"
        summary = run_sfm(SfMConfig(refine_principal_point=refine, threads=THREADS), photos, out)
        assert summary.registered == 12 and summary.cameras == 1
        assert summary.refined_principal_points == (1 if refine else 0)
        (camera,) = pycolmap.Reconstruction(str(out / "sparse")).cameras.values()
        errors[refine] = pose_errors(import_workspace(out).views, gt)[1], camera.principal_point_x
    (rot, cx), (rot_held, cx_held) = errors[True], errors[False]
    assert cx_held == 160 and abs(cx - 148) < 2, cx  # COLMAP's convention: pixel corners at integers
    assert np.median(rot) < 0.5 * np.median(rot_held), (rot, rot_held)
