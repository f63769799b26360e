"""Fusion on an analytic plane workspace: exactness, outlier removal, --conf, duplicates, errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from fusion_scene import colour, make_workspace
from mvsrecon.errors import FormatError, InputError, WorkspaceError
from mvsrecon.fusion import FusedPoints, FusionConfig, fuse_scene, voxel_merge
from mvsrecon.fusion.torch_backend import consumed_pixels
from mvsrecon.io.pfm import write_pfm

pytestmark = pytest.mark.usefixtures("one_thread")  # fusion's tensor ops are small


def test_exact_depth_fuses_onto_the_surface(tmp_path):
    scene, _ = make_workspace(tmp_path, n=6)
    pts, summary = fuse_scene(FusionConfig(), scene, tmp_path, device="cpu")
    assert len(pts) > 1000
    # every point lies on the plane z = 0 up to float32 rounding (coordinates ~1, depths ~3)
    assert np.abs(pts.xyz[:, 2]).max() < 2e-5
    # colours are the texture at the point (bilinear sampling in the sources: small error)
    assert np.abs(pts.rgb.astype(float) - colour(pts.xyz.astype(float))).mean() < 2.0
    # normals are the plane normal, confidences the input ones, visibility lists well formed
    assert np.allclose(pts.normals, [0, 0, 1], atol=1e-5)
    assert np.allclose(pts.confidence, 1.0)
    assert pts.vis_counts.min() >= 1 + FusionConfig().min_views and pts.vis_counts.sum() == pts.vis_indices.size
    assert pts.vis_indices.max() < 6
    assert summary.kept == len(pts) and summary.pixels == 6 * 64 * 48
    assert summary.kept + summary.already_fused + summary.inconsistent + summary.low_confidence == summary.pixels


@pytest.mark.parametrize("method", ["dynamic", "static"])
def test_outliers_removed_inliers_kept(tmp_path, method):
    noise = 1e-3
    scene, outliers = make_workspace(tmp_path, n=8, noise=noise, outliers=0.05, seed=1)
    conf = FusionConfig(method=method, conf=0.0, mark_fused=False)
    pts, summary = fuse_scene(conf, scene, tmp_path, device="cpu")
    dist = np.abs(pts.xyz[:, 2].astype(float))
    n_out = int(sum(m.sum() for m in outliers))
    n_in = summary.pixels - n_out
    # a gross outlier is >= 7 % of the depth (~3.4) off: > 0.1 from the plane along the ray
    far = dist > 0.05
    assert far.sum() <= 0.01 * n_out  # >= 99 % of the outliers removed
    assert (~far).sum() >= 0.9 * n_in  # >= 90 % of the inliers kept
    # kept points are closer to the surface than the input noise (sigma = noise * depth)
    input_mean = noise * 3.4 * np.sqrt(2 / np.pi) * 0.9  # E|N(0, sigma)| times cos(view angle)
    assert dist.mean() < input_mean


def test_conf_threshold_trades_points_for_accuracy(tmp_path):
    scene, _ = make_workspace(tmp_path, n=6, noise=2e-3, outliers=0.02, seed=2, confidence="noise")
    counts, errors = [], []
    for c in (0.0, 0.5, 0.7, 0.9):
        pts, summary = fuse_scene(FusionConfig(conf=c, mark_fused=False), scene, tmp_path, device="cpu")
        counts.append(len(pts))
        errors.append(float(np.abs(pts.xyz[:, 2]).mean()))
        assert summary.low_confidence > 0 or c == 0.0
    assert all(a > b for a, b in zip(counts, counts[1:])) and counts[0] > counts[-1] * 1.5
    assert all(a > b for a, b in zip(errors, errors[1:])) and errors[0] > errors[-1] * 1.2


def test_marking_fused_pixels_removes_duplicates(tmp_path):
    scene, _ = make_workspace(tmp_path, n=6)
    read, s1 = fuse_scene(FusionConfig(mark_fused=True), scene, tmp_path, device="cpu")  # mark_radius 1
    nearest, s2 = fuse_scene(FusionConfig(mark_radius=0.5), scene, tmp_path, device="cpu")
    every, s3 = fuse_scene(FusionConfig(mark_fused=False), scene, tmp_path, device="cpu")
    assert s1.already_fused > s2.already_fused > 0 and s3.already_fused == 0
    assert len(read) < 0.8 * len(nearest) and len(nearest) < 0.5 * len(every)
    # the same surface is still covered: every duplicate-free point cloud cell is occupied
    cells = lambda p: set(map(tuple, np.floor(p.xyz[:, :2] / 0.1).astype(int)))  # noqa: E731
    assert len(cells(read)) >= 0.97 * len(cells(every)) and len(cells(nearest)) >= 0.97 * len(cells(every))


def test_consumed_pixels_by_hand():
    xy = torch.tensor([[2.3, 3.0, 0.2, 9.6], [4.7, 4.0, 0.5, 1.5]])  # 2,4 in a 10 x 6 view (W x H)
    flat = lambda r: sorted(set(consumed_pixels(xy, (6, 10), r).tolist()))  # noqa: E731
    # nearest (half to even): (2, 5), (3, 4), (0, 0), (10 -> outside, 2)
    assert flat(0.5) == sorted([5 * 10 + 2, 4 * 10 + 3, 0])
    # radius 1: the pixels each position is interpolated from: x 2..3 and y 4..5; a pixel centre
    # consumes itself only; x 0..1, y 0..1; the last position its in-view column (9) at y 1..2
    assert flat(1.0) == [0, 1, 10, 11, 19, 29, 42, 43, 52, 53]
    # radius 1.5 around (2.3, 4.7): x 1..3, y 4..5 (6 is outside the view)
    assert sorted(consumed_pixels(xy[:, :1], (6, 10), 1.5).unique().tolist()) == [41, 42, 43, 51, 52, 53]
    assert consumed_pixels(xy, (6, 10), 1.0).dtype == torch.int64


def test_voxel_merge_averages_and_unions(tmp_path):
    scene, _ = make_workspace(tmp_path, n=4)
    pts, _ = fuse_scene(FusionConfig(mark_fused=False), scene, tmp_path, device="cpu")
    merged = voxel_merge(pts, 0.05)
    assert 0 < len(merged) < len(pts)
    assert np.abs(merged.xyz[:, 2]).max() < 2e-5
    assert merged.vis_counts.sum() == merged.vis_indices.size
    assert merged.vis_counts.max() <= 4  # a union of view indices, not a sum
    # hand case: two points in one voxel, one in another
    p = FusedPoints(xyz=np.array([[0.01, 0, 0], [0.03, 0, 0], [0.5, 0, 0]], np.float32),
                    rgb=np.array([[10, 0, 0], [20, 0, 0], [0, 0, 0]], np.uint8), normals=None,
                    confidence=np.array([0.2, 0.4, 1.0], np.float32), vis_counts=np.array([2, 2, 1], np.uint32),
                    vis_indices=np.array([0, 1, 1, 2, 3], np.uint32))
    m = voxel_merge(p, 0.1)
    order = np.argsort(m.xyz[:, 0])
    assert np.allclose(m.xyz[order, 0], [0.02, 0.5])
    assert m.rgb[order, 0].tolist() == [15, 0]
    assert np.allclose(m.confidence[order], [0.3, 1.0])
    assert m.vis_counts[order].tolist() == [3, 1]


def test_static_needs_min_views(tmp_path):
    scene, _ = make_workspace(tmp_path, n=3)
    two, _ = fuse_scene(FusionConfig(method="static", min_views=2), scene, tmp_path, device="cpu")
    three, _ = fuse_scene(FusionConfig(method="static", min_views=3), scene, tmp_path, device="cpu")
    assert len(two) > 0 and len(three) == 0  # only two sources exist


@pytest.mark.parametrize("backend", ["kernels", "torch"])
def test_dynamic_min_views_is_its_smallest_level(tmp_path, backend):
    """n sources at level n for n from min_views: with one source only min_views = 1 keeps pixels;
    with two noisy ones, min_views = 1 keeps what 2 keeps and more, and 3 keeps nothing."""
    scene, _ = make_workspace(tmp_path / "two", n=2)
    keep = lambda m, root=tmp_path / "two", s=scene: len(  # noqa: E731
        fuse_scene(FusionConfig(min_views=m), s, root, device="cpu", backend=backend)[0])
    assert keep(1) > 1000 and keep(2) == 0
    noisy, _ = make_workspace(tmp_path / "three", n=3, noise=1e-3, seed=3)
    one, _ = fuse_scene(FusionConfig(min_views=1, mark_fused=False), noisy, tmp_path / "three", device="cpu",
                        backend=backend)
    two, _ = fuse_scene(FusionConfig(min_views=2, mark_fused=False), noisy, tmp_path / "three", device="cpu",
                        backend=backend)
    three, _ = fuse_scene(FusionConfig(min_views=3), noisy, tmp_path / "three", device="cpu", backend=backend)
    pairs = lambda p: {(int(v), int(q)) for v, q in p.origin}  # noqa: E731
    assert len(three) == 0 and pairs(two) <= pairs(one) and len(one) > len(two) > 1000


def test_missing_normals_give_no_normals(tmp_path):
    scene, _ = make_workspace(tmp_path, n=4, normals=False)
    pts, _ = fuse_scene(FusionConfig(), scene, tmp_path, device="cpu")
    assert pts.normals is None and len(pts) > 0


def test_no_depth_maps_is_a_clear_error(tmp_path):
    scene, _ = make_workspace(tmp_path, n=3)
    for p in (tmp_path / "depth").iterdir():
        p.unlink()
    with pytest.raises(WorkspaceError, match="no depth maps"):
        fuse_scene(FusionConfig(), scene, tmp_path, device="cpu")


def test_no_source_views_is_a_clear_error(tmp_path):
    scene, _ = make_workspace(tmp_path, n=3)
    for v in scene.views:
        v.sources = []
    with pytest.raises(WorkspaceError, match="source view"):
        fuse_scene(FusionConfig(), scene, tmp_path, device="cpu")


def test_wrong_size_depth_map_is_a_clear_error(tmp_path):
    scene, _ = make_workspace(tmp_path, n=3)
    write_pfm(tmp_path / "depth" / "0001.png.pfm", np.ones((10, 12), np.float32))
    with pytest.raises(FormatError, match="12x10 but scene.json says 64x48") as e:
        fuse_scene(FusionConfig(), scene, tmp_path, device="cpu")
    assert e.value.path.name == "0001.png.pfm" and e.value.fix


def test_bad_options_are_input_errors():
    for bad in (FusionConfig(method="median"), FusionConfig(conf=1.5), FusionConfig(voxel=0.0),
                FusionConfig(min_views=0)):
        with pytest.raises(InputError):
            bad.validate()


@pytest.mark.parametrize("backend", ["kernels", "torch"])
def test_chunking_and_cache_size_do_not_change_the_result(tmp_path, backend):
    scene, _ = make_workspace(tmp_path, n=6, noise=1e-3, seed=3)
    conf = FusionConfig(num_src=2)
    a, sa = fuse_scene(conf, scene, tmp_path, device="cpu", backend=backend)
    b, sb = fuse_scene(conf, scene, tmp_path, device="cpu", chunk=3000, cache_size=2, backend=backend)
    assert len(a) == len(b) and np.allclose(a.xyz, b.xyz) and (a.vis_indices == b.vis_indices).all()
    # memory (64x48 px views): the torch path's cache holds at most cache_size views (depth, conf
    # and 7 attributes in float32, as a source its inverse depth and smooth-block mask); the
    # kernels' bank a reference and its 2 sources however small cache_size is (depth, signed
    # inverse depth, confidence and normal in float32, colour in uint8). The default holds
    # num_src + 2 = 4.
    per_view, held = (64 * 48 * (6 * 4 + 3), 3) if backend == "kernels" else (64 * 48 * (9 * 4 + 4 + 1), 2)
    assert sb.peak_cache_bytes <= held * per_view < sa.peak_cache_bytes <= 4 * per_view

