"""`mvsrecon view` and `run --view`: what a folder holds, the live feed, the server while a run works,
Ctrl-C, and the picture a real browser (headless Chromium) draws."""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from mvsrecon.errors import InputError
from mvsrecon.stage import Event
from mvsrecon.synthetic import SyntheticConfig, run_synthetic

pytest.importorskip("viser", reason="the viewer's tests need the view extra: pip install -e '.[view]'")

from viewer.browser import Browser, find_chromium  # noqa: E402
from viewer.config import ViewerConfig  # noqa: E402
from viewer.content import find_content, home_view, read_cloud  # noqa: E402
from viewer.server import DONE, SELECTED, Viewer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
RUN_ARGS = ("--num-src", "3", "--threads", "1")


class Command:
    """An mvsrecon subprocess whose output lines a thread collects."""

    def __init__(self, *args):
        self.proc = subprocess.Popen([sys.executable, "-m", "cli.main", *map(str, args)], cwd=ROOT, env=ENV, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self._reader.start()

    def wait_for(self, pattern: str, timeout: float = 300) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return m
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.1)
        raise AssertionError(f"no line matching {pattern!r}; output:\n" + "".join(self.lines)[-3000:])

    def stop(self, signum: int = signal.SIGINT) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signum)
        try:
            return self.proc.wait(60)
        finally:
            self._reader.join(10)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status == 200 and b"<html" in r.read(2000).lower()
    except OSError:
        return False


def digests(folder: Path) -> dict[str, str]:
    """sha256 of every output but the records of where and when (markers, view records, logs) and
    the database, whose layout follows thread order (tests/test_reproducible.py compares its rows)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.suffix != ".json" and p.relative_to(folder).parts[0] != "logs"
            and p.name != "database.db"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A 6-view synthetic scene run twice, without and with --view; what the viewer answered meanwhile."""
    base = tmp_path_factory.mktemp("view")
    run_synthetic(SyntheticConfig(seed=2, views=6, width=160, height=120), base / "scene")
    plain, viewed = base / "plain", base / "viewed"
    r = subprocess.run([sys.executable, "-m", "cli.main", "run", str(base / "scene" / "images"), str(plain), *RUN_ARGS],
                       cwd=ROOT, env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    cmd = Command("run", base / "scene" / "images", viewed, *RUN_ARGS, "--view", "--port", "0")
    try:
        url = cmd.wait_for(r"viewer: (http://\S+)", 120).group(1)
        during = []  # (answered, the run's cloud exists yet) while the command works
        while not any("stays open" in line for line in cmd.lines) and cmd.proc.poll() is None:
            during.append((answers(url), (viewed / "fusion" / "fused.ply").exists()))
            time.sleep(0.3)
        cmd.wait_for("stays open", 10)
        after = answers(url)
        code = cmd.stop(signal.SIGINT)
    finally:
        cmd.kill()
    return {"plain": plain, "viewed": viewed, "during": during, "after": after, "code": code,
            "output": "".join(cmd.lines)}


def test_run_view_serves_while_the_run_works_and_writes_the_same_bytes(runs):
    during = runs["during"]
    assert any(ok and not cloud for ok, cloud in during), f"the viewer never answered before fusion: {during}"
    assert all(ok for ok, _ in during[1:]), during  # and kept answering
    assert runs["after"], "the viewer must stay open after the run"
    assert runs["code"] == 130, runs["output"][-2000:]
    stopped = runs["output"].split("stays open")[-1]  # a finished run has nothing to resume
    assert "the command had finished; the viewer stopped" in stopped and "resume" not in stopped, stopped
    a, b = digests(runs["plain"]), digests(runs["viewed"])
    assert a == b
    assert {"fused.ply", "fusion/fused.ply", "sparse/images.bin", "dense/depth/0005.png.pfm"} <= set(a)


def test_view_draws_the_cloud_and_the_cameras_in_a_browser_and_stops_on_ctrl_c(runs, tmp_path):
    if find_chromium() is None:
        pytest.skip("no chromium executable (Debian: apt-get install chromium; .ci/run installs it)")
    out = runs["plain"]
    content = find_content(out)
    cloud = read_cloud(content.cloud, 10**9)
    width, height = 1000, 700
    position, look_at, up = home_view(content.cameras, cloud.xyz)
    uv_cloud, _ = project(cloud.xyz, position, look_at, up, width, height)
    uv_cams, _ = project(np.array([c.center for c in content.cameras]), position, look_at, up, width, height)
    # 10-pixel cells the cloud covers, away from the control panel (top right) and the window's edge
    cells = np.zeros((height // 10, width // 10), bool)
    inside = (uv_cloud[:, 0] >= 0) & (uv_cloud[:, 0] < width) & (uv_cloud[:, 1] >= 0) & (uv_cloud[:, 1] < height)
    cu, cv = (uv_cloud[inside] // 10).astype(int).T
    cells[cv, cu] = True
    cells[: 380 // 10, (width - 360) // 10:] = False
    assert cells.sum() > 100, "the test's own projection puts the cloud out of the window"
    palette = set(map(tuple, cloud.rgb // 16))

    def drawn(picture: np.ndarray) -> tuple[float, float, int]:
        """(share of the cloud's cells drawn, share of those pixels in the cloud's colours, cameras
        whose frustum apex has the frustum colour around it)."""
        px = picture[: cells.shape[0] * 10, : cells.shape[1] * 10].reshape(cells.shape[0], 10, cells.shape[1], 10, 3)
        px = px.transpose(0, 2, 1, 3, 4)[cells].reshape(-1, 3).astype(int)
        fg = px[np.abs(px - 255).sum(1) > 30]
        in_palette = np.mean([tuple(c) in palette for c in fg // 16]) if len(fg) else 0.0
        orange = np.abs(picture.astype(int) - DONE).max(-1) < 60
        apexes = sum(bool(orange[max(0, int(v) - 6): int(v) + 7, max(0, int(u) - 6): int(u) + 7].any())
                     for u, v in uv_cams if 0 <= u < width - 360 and 0 <= v < height)
        return len(fg) / len(px), float(in_palette), apexes

    visible_apexes = sum(0 <= u < width - 360 and 0 <= v < height for u, v in uv_cams)
    assert visible_apexes >= 1, "the test's own projection puts every camera out of the window"
    cmd = Command("view", out, "--port", "0")
    try:
        url = cmd.wait_for(r"\(run\): (http://\S+)", 120).group(1)
        assert "cloud: all" in "".join(cmd.lines)
        with Browser(width, height) as browser:
            browser.open(url)
            try:
                picture = browser.wait_for(lambda p: (lambda d: d[0] > 0.6 and d[2] >= visible_apexes / 2)(drawn(p)),
                                           timeout=120)
            except TimeoutError:
                from PIL import Image

                Image.fromarray(browser.screenshot()).save(tmp_path / "viewer.png")
                raise AssertionError(f"not drawn: {drawn(browser.screenshot())}; picture in {tmp_path / 'viewer.png'}")
            text = browser.evaluate("document.body.innerText")
        covered, in_palette, apexes = drawn(picture)
        print(f"cloud cells drawn {covered:.2f}, in the cloud's colours {in_palette:.2f}, frustum apexes {apexes}/"
              f"{visible_apexes}")
        assert covered > 0.6 and in_palette > 0.5 and apexes >= visible_apexes / 2
        assert f"cloud: all {cloud.total:,} points" in text and f"cameras: {len(content.cameras)}" in text
        assert cmd.stop(signal.SIGINT) == 130
        assert "interrupted (the viewer stopped)" in "".join(cmd.lines)
    finally:
        cmd.kill()


def project(xyz: np.ndarray, position, look_at, up, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,2) pixels and (N,) depths of world points in the viewer's start camera (vertical FOV of
    viewer.server, the window's aspect)."""
    from viewer.server import FOV

    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rel = np.asarray(xyz, np.float64) - position
    z = rel @ forward
    f = (height / 2) / np.tan(FOV / 2)
    return np.stack([width / 2 + f * (rel @ right) / z, height / 2 + f * (rel @ down) / z], 1), z


def test_what_each_kind_of_folder_shows(runs, tmp_path):
    out = runs["plain"]
    run = find_content(out)
    assert run.kind == "run" and len(run.cameras) == 6 and run.depth_root == out / "dense"
    assert run.cloud == out / "fusion" / "fused.ply" and run.sparse_xyz is not None
    assert all(c.image is not None and c.image.is_file() for c in run.cameras)
    ply = find_content(out / "fused.ply")  # a cloud inside a run shows the run's cameras too
    assert ply.kind == "cloud" and ply.cloud == out / "fused.ply" and len(ply.cameras) == 6
    sample = find_content(ROOT / "sample_scenes" / "objects")  # a COLMAP workspace: sparse/ + images/
    assert sample.kind == "colmap model" and len(sample.cameras) == 12 and sample.cameras[0].image.is_file()
    assert len(sample.sparse_xyz) > 1000
    for bad in (tmp_path / "missing", tmp_path):
        with pytest.raises(InputError, match="nothing to view"):
            find_content(bad)
    # the point budget keeps every k-th point and says so; the per-view counts are those of the .vis
    from mvsrecon.io.vis import read_vis

    full = read_cloud(run.cloud, 10**9, views=6)
    some = read_cloud(run.cloud, 1000, views=6)
    assert full.kept == f"all {full.total:,} points" and some.stride == -(-full.total // 1000)
    assert len(some.xyz) <= 1000 and np.array_equal(some.xyz, full.xyz[:: some.stride])
    assert f"every {some.stride}" in some.kept and "--max-points" in some.kept
    counted = np.bincount(np.concatenate(read_vis(vis := run.cloud.with_name("fused.ply.vis"))), minlength=6)
    assert vis.is_file() and np.array_equal(full.per_view, counted) and counted.sum() >= full.total


def test_the_live_feed_shows_each_stage_as_its_events_arrive(runs):
    """The events of a run, replayed over its finished folder: cameras after SfM, a frustum per
    finished depth map, the cloud after fusion, and the progress in the panel."""
    from viewer.live import LiveFeed

    out = runs["plain"]
    staged = out.parent / "staged"
    viewer = Viewer(ViewerConfig(port=0))
    try:
        feed = LiveFeed(viewer, staged)  # nothing there yet
        assert viewer.cameras == [] and viewer.cloud is None
        staged.symlink_to(out)
        feed(Event("sfm", "end", status="done"))
        feed(Event("depth", "start", "views", total=6))
        feed(Event("depth", "item", "0003.png", "done", info={"seconds": 0.2}))
        feed.close()
        assert len(viewer.cameras) == 6 and viewer.depth_root == staged / "dense" and viewer.cloud is None
        assert tuple(viewer._frustums["0003.png"].color) == SELECTED  # the latest map is the one the panel shows
        assert tuple(viewer._frustums["0000.png"].color) == DONE
        assert "depth**: 1/6 views" in viewer._progress.content
        feed = LiveFeed(viewer, staged)
        feed(Event("fusion", "end", info={"summary": None}))
        feed.close()
        assert viewer.cloud is not None and viewer.cloud.total == read_cloud(out / "fused.ply", 10**9).total
        assert not feed.errors
        assert answers(viewer.url)
    finally:
        viewer.close()


def test_bad_options_and_a_missing_viser_are_errors_that_say_the_fix(runs, monkeypatch, capsys):
    from cli.main import main

    for args, text in ((["--port", "70000"], "--port"), (["--max-points", "0"], "--max-points")):
        with pytest.raises(SystemExit) as e:
            main(["view", str(runs["plain"]), *args])
        assert e.value.code == 2 and text in capsys.readouterr().err
    out = runs["plain"].parent / "refused"
    with pytest.raises(SystemExit) as e:  # checked with the run's own options, before any work
        main(["run", str(runs["plain"].parent / "scene" / "images"), str(out), "--view", "--port", "-1"])
    assert e.value.code == 2 and "--port" in capsys.readouterr().err and not out.exists()
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser raises ImportError
    with pytest.raises(SystemExit) as e:
        main(["view", str(runs["plain"])])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "pip install 'mvsrecon[view]'" in err


def test_the_viewer_shows_a_mesh_beside_the_cloud_and_filters_by_confidence(runs, tmp_path):
    from mvsrecon.io.ply import write_mesh_ply

    out = tmp_path / "run"
    shutil.copytree(runs["plain"], out, symlinks=True)
    write_mesh_ply(out / "mesh.ply", np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32), np.array([[0, 1, 2]]))
    content = find_content(out)
    assert content.mesh == out / "mesh.ply" and find_content(out / "mesh.ply").kind == "mesh"
    viewer = Viewer(ViewerConfig(port=0, max_points=2000))
    try:
        viewer.show(content)
        cloud = viewer.cloud
        assert cloud.stride > 1 and len(cloud.xyz) <= 2000 and viewer._mesh_handle is not None
        assert len(viewer._cloud_handle.points) == len(cloud.xyz)
        viewer._min_conf.value = 0.9
        viewer._draw_cloud()
        assert len(viewer._cloud_handle.points) == int((cloud.confidence >= 0.9).sum()) < len(cloud.xyz)
        viewer.select("0002.png")
        assert "fused points it contributed: " + f"{int(cloud.per_view[2]):,}" in viewer._view_text.content
        assert viewer._photo.visible and viewer._depth.visible and viewer._confidence.visible
    finally:
        viewer.close()


def test_infer_view_serves_the_workspace_while_the_depth_stage_works(runs, tmp_path):
    scene = runs["plain"].parent / "scene"  # true cameras: sparse/ + images/
    cmd = Command("infer", scene, "--out", tmp_path / "ws", *RUN_ARGS, "--view", "--port", "0")
    try:
        url = cmd.wait_for(r"viewer: (http://\S+)", 120).group(1)
        assert answers(url)
        cmd.wait_for("stays open", 300)
        assert answers(url) and (tmp_path / "ws" / "depth" / "0005.png.pfm").is_file()
        assert cmd.stop(signal.SIGINT) == 130
    finally:
        cmd.kill()
