"""The compiled CPU kernels of fusion against the torch path they replace on the CPU: the per-pair
round trip against ``reproject``, whole fusions of both backends against each other, and the
small pieces (signed inverse depth, bit marks, the view bank) by hand."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fusion_scene import make_workspace
from mvsrecon.depth.workspace import load
from mvsrecon.fusion import FusedPoints, FusionConfig, fuse_scene, kernels
from mvsrecon.fusion.kernel_backend import relative_maps
from mvsrecon.fusion.types import FusedPixels
from mvsrecon.fusion.workspace import ViewBank
from mvsrecon.geometry.consistency import MAX_SPREAD, depth_lookup, reproject
from mvsrecon.io.images import read_image, write_image
from mvsrecon.io.pfm import read_pfm, write_pfm
from mvsrecon.io.ply import write_ply
from mvsrecon.scene.model import Scene, View
from mvsrecon.synthetic import SyntheticConfig, run_synthetic

pytestmark = pytest.mark.usefixtures("one_thread")  # fusion's tensor ops are small


def _view(cx: float, *, yaw: float = 0.0, w: int = 40, h: int = 30, name: str = "v") -> View:
    K = np.array([[36.0, 0, (w - 1) / 2], [0, 36.0, (h - 1) / 2], [0, 0, 1]])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.array([cx, 0.0, 0.0])
    return View(name=name, image_path=f"{name}.png", width=w, height=h, K=K, T=T)


def _matched(a, b):
    """(common keys, indices into a, into b) of the points of clouds a and b made from one reference pixel."""
    key = lambda p: p.origin[:, 0] * 10 ** 7 + p.origin[:, 1]  # noqa: E731
    return np.intersect1d(key(a), key(b), return_indices=True)


def _rough_depth(h: int, w: int, seed: int) -> np.ndarray:
    """A tilted plane with a step edge, holes and outlier pixels: every branch of the depth read."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    d = 3.0 + 0.02 * x + 0.01 * y
    d[:, w // 2:] *= 0.8  # a depth edge
    d[rng.random((h, w)) < 0.05] = 0.0  # holes
    out = rng.random((h, w)) < 0.05
    d[out] *= rng.uniform(0.5, 1.5, out.sum())  # outliers
    return d


def test_round_trip_matches_reproject():
    ref, src = _view(0.0), _view(0.4, yaw=0.05, w=44, h=28)
    d_ref = _rough_depth(ref.height, ref.width, seed=1)
    d_src = _rough_depth(src.height, src.width, seed=2)
    yy, xx = np.nonzero(d_ref > 0)
    d = d_ref[yy, xx]
    # torch, float64
    t64 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    lookup = depth_lookup(t64(d_src)[None])
    rep = reproject(t64(d), t64(np.stack([xx, yy])), t64(ref.K), t64(ref.T), t64(d_src)[None], t64(src.K)[None],
                    t64(src.T)[None], src_lookup=lookup)
    # kernel, float64
    maps, _ = relative_maps(ref, [src])
    at, pt, err, dd = np.empty((2, d.size)), np.empty((3, d.size)), np.empty(d.size), np.empty(d.size)
    inv = kernels.signed_inverse(lookup.inv[0].numpy(), lookup.smooth[0].numpy())[None]  # 1,H,W
    kernels.round_trip(xx.astype(np.float64), yy.astype(np.float64), d, maps, inv, MAX_SPREAD,
                       float(np.finfo(np.float64).tiny), at, pt, err, dd)
    valid = rep.valid[0].numpy()
    assert 0.3 < valid.mean() < 0.95  # both valid and invalid pairs are exercised
    assert (np.isfinite(err) == valid).all()
    assert np.allclose(err[valid], rep.reproj_error[0].numpy()[valid], rtol=1e-9, atol=1e-9)
    assert np.allclose(dd[valid], rep.depth_diff[0].numpy()[valid], rtol=1e-9, atol=1e-12)
    assert np.allclose(at[:, valid], rep.src_at[0].numpy()[:, valid], atol=1e-9)
    assert np.allclose(pt[:, valid], rep.src_points[0].numpy()[:, valid], rtol=1e-9, atol=1e-9)
    # the robust read moved some positions off the landing point (edges, holes, outliers)
    moved = np.abs(at[:, valid] - rep.src_xy[0].numpy()[:, valid]).max(axis=0) > 1e-6
    assert moved.any() and not moved.all()


def test_signed_inverse_by_hand():
    inv = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [2.0, 1.0, 1.0]])
    smooth = depth_lookup(torch.tensor(1 / np.where(inv > 0, inv, np.inf))[None]).smooth[0].numpy()
    # blocks: (0,0) smooth; (0,1) has a hole; (1,0) has 2.0 vs 1.0; (1,1) smooth
    assert smooth.tolist() == [[True, False], [False, True]]
    got = kernels.signed_inverse(inv, smooth)
    assert got.tolist() == [[1.0, -1.0, -0.0], [-1.0, 1.0, -1.0], [-2.0, -1.0, -1.0]]


def test_fused_pixels_mark_and_merge():
    marks = FusedPixels(Scene(views=[_view(0.0, w=50, h=30, name="a"), _view(1.0, w=50, h=30, name="b")]))
    flat = np.random.default_rng(0).choice(1500, 300, replace=False)  # set_bits in np.packbits's bit order
    marks.mark(0, flat)
    m = np.zeros(1500, np.uint8)
    m[[7, 1499]] = 1
    marks.merge(0, m)
    want = np.zeros(1500, bool)
    want[[*flat, 7, 1499]] = True
    assert np.array_equal(marks.get(0).reshape(-1), want)
    marks.drop(1)
    marks.merge(1, m)  # a view already used as reference takes no marks
    marks.mark(1, flat)
    assert not marks.get(1).any()


@pytest.mark.parametrize("method,mark_radius,max_spread,min_views", [
    ("dynamic", 1.0, MAX_SPREAD, 1), ("static", 1.0, MAX_SPREAD, 1), ("dynamic", 0.5, 0.01, 2), ("static", 1.5, 0.01, 2)])
def test_backends_make_the_same_points(tmp_path, method, mark_radius, max_spread, min_views):
    scene, _ = make_workspace(tmp_path, n=6, noise=2e-3, outliers=0.1, seed=5, confidence="noise")
    conf = FusionConfig(method=method, conf=0.3, mark_radius=mark_radius, max_spread=max_spread, min_views=min_views)
    a, sa = fuse_scene(conf, scene, tmp_path, device="cpu", backend="kernels")
    b, sb = fuse_scene(conf, scene, tmp_path, device="cpu", backend="torch")
    assert len(a) > 1000 and sa.pixels == sb.pixels and sa.low_confidence == sb.low_confidence
    # the same pixels are kept, up to float rounding at a threshold (float64 kernel vs float32 torch)
    common, ia, ib = _matched(a, b)
    assert len(common) >= 0.999 * max(len(a), len(b))
    # ... from the same views (a source at a threshold may differ), and then the same means
    # (but for a pixel read across a rounding tie: the nearest source pixel of a position at .5)
    same = a.vis_counts[ia] == b.vis_counts[ib]
    assert same.mean() > 0.995
    ia, ib = ia[same], ib[same]
    assert np.allclose(a.xyz[ia], b.xyz[ib], atol=1e-4)
    assert (np.abs(a.rgb[ia].astype(int) - b.rgb[ib]).max(axis=1) <= 1).mean() > 0.999
    assert (np.abs(a.confidence[ia] - b.confidence[ib]) < 1e-5).mean() > 0.999
    assert (np.abs(a.normals[ia] - b.normals[ib]).max(axis=1) < 1e-5).mean() > 0.999


def test_backends_agree_on_a_rendered_scene(tmp_path):
    """Edges, occlusions and outliers of a rendered scene (the plane workspace has none)."""
    from mvsrecon.synthetic.gt_workspace import gt_depth_workspace

    run_synthetic(SyntheticConfig(seed=2, views=5, width=96, height=72), tmp_path / "scene")
    gt_depth_workspace(tmp_path / "scene", tmp_path / "ws", noise=5e-4, outliers=0.05, seed=1)
    scene = load(tmp_path / "ws")
    a, _ = fuse_scene(FusionConfig(conf=0.0), scene, tmp_path / "ws", device="cpu", backend="kernels")
    b, _ = fuse_scene(FusionConfig(conf=0.0), scene, tmp_path / "ws", device="cpu", backend="torch")
    common, ia, ib = _matched(a, b)
    assert len(a) > 2000 and len(common) >= 0.995 * max(len(a), len(b))
    assert np.median(np.abs(a.xyz[ia] - b.xyz[ib])) < 1e-5


def test_view_bank_keeps_what_is_asked_and_reuses_the_oldest_slot(tmp_path):
    scene, _ = make_workspace(tmp_path, n=5)
    bank = ViewBank(scene, tmp_path, list(range(5)), slots=3, want_normals=True)
    assert bank.load([0, 1, 2]).tolist() == [0, 1, 2] and bank.loads == 3
    assert bank.load([2, 0]).tolist() == [2, 0] and bank.loads == 3  # cached: nothing read
    # view 3 takes the least recently used slot that is not asked for (view 1's)
    assert bank.load([3, 0]).tolist() == [1, 0] and bank.loads == 4
    v = scene.views[3]
    depth = read_pfm(tmp_path / "depth" / f"{v.name}.pfm")
    assert np.array_equal(bank.depth[1, :v.height, :v.width], depth)
    assert np.allclose(np.abs(bank.inv[1]), 1 / depth)
    with pytest.raises(ValueError):
        bank.load([0, 1, 2, 3])
    assert bank.peak_bytes == 3 * v.height * v.width * (6 * 4 + 3)  # depth, inverse, 4 attributes; uint8 rgb
    assert np.array_equal(bank.confidence[1, :v.height, :v.width], read_pfm(tmp_path / "confidence" / f"{v.name}.pfm"))
    json.dumps(bank.peak_bytes)  # a plain int for stage.json


def test_assemble_view_cleans_the_maps_by_hand():
    depth_raw = np.array([[1.0, np.nan, -2.0], [np.inf, -np.inf, 3.0]], np.float32)[::-1]  # bottom-up, as PFM
    conf_raw = np.array([[0.5, np.nan, 1.0], [0.0, 0.25, 0.75]], np.float32)
    normal_raw = np.zeros((2, 3, 3), np.float32)
    normal_raw[0, 0] = [np.nan, 0.6, 0.8]
    image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    depth, rgb, attr = np.empty((2, 3), np.float32), np.empty((2, 3, 3), np.uint8), np.empty((2, 3, 4), np.float32)
    kernels.assemble_view(depth_raw, conf_raw, normal_raw, image, depth, rgb, attr)
    assert depth.tolist() == [[0.0, 0.0, 3.0], [1.0, 0.0, 0.0]]
    assert attr[..., 0].tolist() == [[0.5, 0.0, 1.0], [0.0, 0.25, 0.75]]
    assert rgb.tolist() == image.tolist()
    assert attr[0, 0, 1:].tolist() == pytest.approx([0.0, 0.6, 0.8])
    # no confidence map: all ones; no normals: the confidence only
    attr1 = np.empty((2, 3, 1), np.float32)
    kernels.assemble_view(depth_raw, np.zeros((0, 0), np.float32), np.zeros((0, 0, 3), np.float32), image, depth,
                          rgb, attr1)
    assert (attr1 == 1).all()


def test_big_endian_maps_read_like_little_endian_ones(tmp_path):
    from mvsrecon.fusion.workspace import read_view_arrays

    scene, _ = make_workspace(tmp_path, n=2)
    v = scene.views[0]
    little = read_view_arrays(v, tmp_path, want_normals=True)
    path = tmp_path / "depth" / f"{v.name}.pfm"
    d = little[0]
    # rewrite the depth map big-endian (positive scale), rows bottom-up
    path.write_bytes(f"Pf\n{d.shape[1]} {d.shape[0]}\n1.0\n".encode() + d[::-1].astype(">f4").tobytes())
    big = read_view_arrays(v, tmp_path, want_normals=True)
    assert all(np.array_equal(a, b) for a, b in zip(little, big))


def test_backends_agree_when_the_views_differ_in_size(tmp_path):
    """Real workspaces (COLMAP's undistortion) have views of different sizes: the bank pads them."""
    scene, _ = make_workspace(tmp_path, n=6, noise=1e-3, seed=2)
    for i, (dh, dw) in ((1, (5, 7)), (3, (0, 11)), (4, (9, 0))):  # crop the bottom / right: K stays
        v = scene.views[i]
        v.height, v.width = v.height - dh, v.width - dw
        for sub in ("depth", "confidence", "normal"):
            path = tmp_path / sub / f"{v.name}.pfm"
            write_pfm(path, read_pfm(path)[:v.height, :v.width])
        write_image(tmp_path / v.image_path, read_image(tmp_path / v.image_path)[:v.height, :v.width])
    a, _ = fuse_scene(FusionConfig(), scene, tmp_path, device="cpu", backend="kernels")
    b, _ = fuse_scene(FusionConfig(), scene, tmp_path, device="cpu", backend="torch")
    common, ia, ib = _matched(a, b)
    assert len(a) > 1000 and len(common) >= 0.999 * max(len(a), len(b))
    assert np.allclose(a.xyz[ia], b.xyz[ib], atol=1e-4)
    assert len(kernels.fuse_pixels.signatures) == 1  # one compiled variant whatever the view sizes
    # the cropped views' points come from inside them
    for i in (1, 3, 4):
        v = scene.views[i]
        pix = a.origin[a.origin[:, 0] == i, 1]
        assert pix.size and (pix // v.width < v.height).all()


def test_the_cloud_written_part_by_part_is_the_same_file(tmp_path):
    from mvsrecon.fusion.output import write_fused
    from mvsrecon.io.vis import vis_path, write_vis

    scene, _ = make_workspace(tmp_path / "ws", n=5, noise=1e-3, seed=4)
    parts, summary = fuse_scene(FusionConfig(), scene, tmp_path / "ws", device="cpu", chunk=4000, parts_only=True)
    assert len(parts) > 3 and summary.points == sum(len(p) for p in parts)
    write_fused(tmp_path / "a.ply", parts)
    whole = FusedPoints.concatenate(parts, True)  # the one-array writers, as a reference
    write_ply(tmp_path / "b.ply", whole.xyz, rgb=whole.rgb, normals=whole.normals,
              extra={"confidence": whole.confidence, "num_views": whole.vis_counts})
    write_vis(vis_path(tmp_path / "b.ply"), whole.vis_counts, whole.vis_indices)
    assert (tmp_path / "a.ply").stat().st_size > 0
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    assert vis_path(tmp_path / "a.ply").read_bytes() == vis_path(tmp_path / "b.ply").read_bytes()


def test_importing_and_fusing_leave_the_process_settings_as_they_were(tmp_path):
    """numba's threading-layer priority, numpy's huge-page advice and the thread counts before
    importing fusion, after, and after runs of each backend (in a fresh interpreter, where numba's
    threads have not started yet: starting them resets torch's thread count)."""
    code = f"""if True:
        import json, pathlib
        import numba, torch
        from numpy._core import multiarray
        torch.set_num_threads(1)
        state = lambda: [numba.config.THREADING_LAYER_PRIORITY, multiarray._get_madvise_hugepage(),
                         torch.get_num_threads()]
        before = state()
        from fusion_scene import make_workspace
        from mvsrecon.fusion import FusionConfig, fuse_scene, kernels
        imported = state()
        scene, _ = make_workspace(pathlib.Path({str(tmp_path)!r}), n=3)
        for backend, threads in (("kernels", None), ("kernels", 2), ("torch", 2)):
            fuse_scene(FusionConfig(), scene, {str(tmp_path)!r}, device="cpu", backend=backend, threads=threads)
        print(json.dumps([before, imported, state(), numba.get_num_threads(), numba.config.NUMBA_NUM_THREADS]))
    """
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), str(Path(__file__).parent)])}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    before, imported, after, numba_threads, numba_default = json.loads(r.stdout.splitlines()[-1])
    assert before == imported == after and numba_threads == numba_default
