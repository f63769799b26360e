"""Fusion of a synthetic scene's ground-truth depth (exact, then noisy with gross outliers),
measured against the GT mesh; and the fusion stage end to end (stage.json, PLY, .vis)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mvsrecon.errors import StageConfigError, WorkspaceError
from mvsrecon.eval import load_ground_truth, mesh_distances
from mvsrecon.depth.workspace import load
from mvsrecon.fusion import FusionConfig, fuse_scene, run_fusion
from mvsrecon.io.vis import read_vis
from mvsrecon.synthetic.gt_workspace import gt_depth_workspace
from mvsrecon.io.pfm import read_pfm
from mvsrecon.io.ply import read_ply
from mvsrecon.synthetic import SyntheticConfig, run_synthetic

pytestmark = pytest.mark.usefixtures("one_thread")  # fusion's tensor ops are small

NOISE = 3e-4  # relative; the dynamic check keeps ~92 % of the verifiable pixels at this level with 6 views


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    run_synthetic(SyntheticConfig(seed=0, views=6, width=128, height=96), root / "scene")
    gt_depth_workspace(root / "scene", root / "exact")
    gt_depth_workspace(root / "scene", root / "noisy", noise=NOISE, outliers=0.05, seed=1)
    info = json.loads((root / "scene" / "gt" / "scene.json").read_text())
    return root, load_ground_truth(root / "scene" / "gt"), info


def _dist(pts, gt):
    return mesh_distances(pts.xyz, gt.points, gt.faces)


def test_exact_depth_lands_on_the_gt_surface(synthetic):
    root, gt, info = synthetic
    scene = load(root / "exact")
    tol = info["mesh"]["tolerance"]  # the GT mesh approximates curved primitives within this
    pts, summary = fuse_scene(FusionConfig(average=False), scene, root / "exact", device="cpu")
    assert len(pts) > 5000 and summary.inconsistent < 0.5 * summary.pixels
    assert _dist(pts, gt).max() <= tol + 1e-5 * gt.extent  # float32 rounding only
    # averaging with the sources mixes neighbouring surface samples at creases: small, rare deviations
    avg, _ = fuse_scene(FusionConfig(), scene, root / "exact", device="cpu")
    d = _dist(avg, gt)
    assert np.quantile(d, 0.99) < 5e-4 * gt.extent and d.mean() < 5e-5 * gt.extent


def test_exact_depth_the_dynamic_check_keeps_what_the_static_check_keeps(synthetic):
    """On exact maps every verifiable pixel should pass both checks: the robust depth read must
    not take steep surfaces for depth edges."""
    root, _, _ = synthetic
    scene = load(root / "exact")
    keys = lambda p: {(int(v), int(q)) for v, q in p.origin}  # noqa: E731
    dyn, _ = fuse_scene(FusionConfig(mark_fused=False), scene, root / "exact", device="cpu")
    sta, _ = fuse_scene(FusionConfig(method="static", mark_fused=False), scene, root / "exact", device="cpu")
    assert len(keys(dyn) & keys(sta)) >= 0.95 * len(keys(sta))


def test_noise_and_outliers(synthetic):
    root, gt, _ = synthetic
    exact, _ = fuse_scene(FusionConfig(mark_fused=False), load(root / "exact"), root / "exact", device="cpu")
    scene = load(root / "noisy")
    pts, _ = fuse_scene(FusionConfig(conf=0.0, mark_fused=False), scene, root / "noisy", device="cpu")
    # outliers carry confidence 0.3 in this workspace (kept in play by --conf 0)
    outlier = {i: read_pfm(root / "noisy" / "confidence" / f"{v.name}.pfm").reshape(-1) < 0.5
               for i, v in enumerate(scene.views)}
    is_out = np.array([outlier[v][p] for v, p in pts.origin])
    n_out = sum(int(m.sum()) for m in outlier.values())
    assert n_out > 1000
    assert is_out.sum() <= 0.01 * n_out  # >= 99 % of the outliers removed
    # inliers: of the pixels that exact depth verifies, >= 90 % are still kept with noise
    verifiable = {(int(v), int(p)) for v, p in exact.origin if not outlier[int(v)][p]}
    kept = {(int(v), int(p)) for v, p in pts.origin} & verifiable
    assert len(kept) >= 0.9 * len(verifiable)
    # the kept points are closer to the surface than the input noise, E|N(0, NOISE * depth)|
    depth = np.array([read_pfm(root / "exact" / "depth" / f"{scene.views[v].name}.pfm").reshape(-1)[p]
                      for v, p in pts.origin[::50]])
    noise_level = NOISE * depth.mean() * np.sqrt(2 / np.pi)
    assert _dist(pts, gt)[~is_out].mean() < noise_level


def test_run_fusion_stage(synthetic, tmp_path):
    from mvsrecon.stage import marker_path

    root, _, _ = synthetic
    ws = root / "exact"
    out = tmp_path / "fused" / "fused.ply"
    events = []
    summary = run_fusion(FusionConfig(), ws, out, device="cpu", progress=events.append)
    kinds = [e.kind for e in events]
    assert kinds[0] == "start" and kinds[-1] == "end" and kinds.count("item") == 6
    assert {e.stage for e in events} == {"fusion"} and events[-1].info["summary"] is summary
    cloud = read_ply(out)
    marker = json.loads(marker_path(out).read_text())
    assert marker_path(out).name == "fused.ply.stage.json"
    assert marker["stage"] == "fusion" and marker["complete"] and not summary.reused
    assert len(cloud["xyz"]) == summary.points == marker["summary"]["points"] > 0
    assert {"normals", "rgb", "confidence", "num_views"} <= set(cloud)
    vis = read_vis(out.with_name("fused.ply.vis"))
    assert len(vis) == len(cloud["xyz"])
    assert all(len(v) == n for v, n in zip(vis[:100], cloud["num_views"][:100]))
    assert max(int(v.max()) for v in vis) < 6
    # same config: skipped, returning the marker's summary; different config: refused unless --overwrite
    events.clear()
    again = run_fusion(FusionConfig(), ws, out, device="cpu", progress=events.append)
    assert [(e.kind, e.status) for e in events] == [("end", "skipped")]
    assert again.reused and again.points == summary.points and again.kept == summary.kept
    with pytest.raises(StageConfigError, match="--conf"):
        run_fusion(FusionConfig(conf=0.9), ws, out, device="cpu")
    run_fusion(FusionConfig(conf=0.9), ws, out, device="cpu", overwrite=True)
    assert json.loads(marker_path(out).read_text())["config"]["fusion"]["conf"] == 0.9


def test_not_a_workspace(tmp_path):
    with pytest.raises(WorkspaceError, match="no scene.json"):
        run_fusion(FusionConfig(), tmp_path, device="cpu")


def test_colmap_vis_files_read_back_with_view_indices(synthetic, tmp_path):
    """COLMAP's own fusion output: our .vis reader parses it, and its image indices are view indices."""
    pycolmap = pytest.importorskip("pycolmap")
    root, _, _ = synthetic
    ws = tmp_path / "colmap_ws"
    scene = gt_depth_workspace(root / "scene", ws, colmap=True)
    pycolmap.stereo_fusion(str(ws / "fused.ply"), str(ws), input_type="photometric", output_type="PLY")
    cloud = read_ply(ws / "fused.ply")
    vis = read_vis(ws / "fused.ply.vis")
    assert len(vis) == len(cloud["xyz"]) > 100
    # each point is seen, at its depth, by the views its visibility list names (indices = positions
    # in scene.views, i.e. the image order of the sparse model the workspace holds)
    depth = [read_pfm(ws / "depth" / f"{v.name}.pfm") for v in scene.views]
    seen = total = 0
    for X, views in zip(cloud["xyz"][::20].astype(float), vis[::20]):
        for j in views:
            v = scene.views[int(j)]
            c = v.R @ X + v.t
            x, y = np.round((v.K @ c)[:2] / c[2]).astype(int)
            total += 1
            if c[2] > 0 and 0 <= x < v.width and 0 <= y < v.height:
                seen += abs(depth[int(j)][y, x] - c[2]) < 0.02 * c[2]
    assert seen >= 0.9 * total
