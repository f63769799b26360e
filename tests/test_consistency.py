"""Consistency checks: round trips computed by hand on planes seen by translated cameras."""
from __future__ import annotations

import math

import pytest
import torch

from mvsrecon.geometry.consistency import (Reprojection, dynamic_agreement, reproject, round_trip_maps,
                                            sample_depth, static_agreement)

F, CX, CY = 100.0, 15.0, 10.0
W, H = 32, 21


def _K():
    return torch.tensor([[F, 0, CX], [0, F, CY], [0, 0, 1.0]], dtype=torch.float64)


def _pose(center_x: float) -> torch.Tensor:
    """World-to-camera of a camera at (center_x, 0, 0) of a rig looking down its +z; the rig itself is
    rotated and moved in the world, so that poses composed in the wrong order give other maps."""
    c, s = math.cos(0.3), math.sin(0.3)
    rig = torch.tensor([[c, 0, s, 0.4], [0, 1, 0, -0.2], [-s, 0, c, 1.5], [0, 0, 0, 1]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = -center_x
    return T @ rig


def test_sample_depth_is_exact_on_a_tilted_plane():
    # plane n.X = c seen by camera K at the origin: 1/z = (n . K^-1 [x,y,1]) / c, affine in x, y
    n, c = torch.tensor([0.2, -0.1, 1.0], dtype=torch.float64), 3.0
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    rays = torch.linalg.inv(_K()) @ torch.stack([xs.flatten(), ys.flatten(), torch.ones(H * W, dtype=torch.float64)])
    depth = (c / (n @ rays)).reshape(1, H, W)
    g = torch.Generator().manual_seed(0)
    xy = torch.stack([torch.rand(50, generator=g, dtype=torch.float64) * (W - 1),
                      torch.rand(50, generator=g, dtype=torch.float64) * (H - 1)]).unsqueeze(0)
    exact = c / (n @ (torch.linalg.inv(_K()) @ torch.cat([xy[0], torch.ones(1, 50, dtype=torch.float64)])))
    got, at = sample_depth(depth, xy)
    assert torch.allclose(at, xy, rtol=0, atol=1e-12)
    assert torch.allclose(got[0], exact, rtol=1e-12)
    # next to an invalid pixel or an outlier: interpolated over the corners that agree with the
    # nearest pixel, never mixed with the hole or the outlier
    depth[0, 5, 5] = 0
    depth[0, 10, 10] *= 1.5
    pts = torch.tensor([[[5.4, 5.6, 7.0, 9.7, 9.2], [5.4, 5.6, 7.0, 9.7, 9.4]]], dtype=torch.float64)
    got, at = sample_depth(depth, pts)
    got, at = got[0], at[0]
    # the depth read belongs to the plane at the position returned
    on_plane = c / (n @ (torch.linalg.inv(_K()) @ torch.cat([at, torch.ones(1, 5, dtype=torch.float64)])))
    assert got[0] == 0  # the nearest pixel (5, 5) is invalid
    assert torch.isclose(got[1], on_plane[1], rtol=1e-12) and not torch.equal(at[:, 1], pts[0, :, 1])
    assert torch.equal(at[:, 2], pts[0, :, 2]) and torch.isclose(got[2], on_plane[2], rtol=1e-12)  # plain bilinear
    assert got[3] == depth[0, 10, 10] and at[:, 3].tolist() == [10, 10]  # the outlier is the nearest pixel
    assert torch.isclose(got[4], on_plane[4], rtol=1e-12)  # the outlier is a far corner: left out


def test_sample_depth_reads_a_steep_plane_as_one_surface():
    # a plane at ~65 degrees to the view: 1.5-2.9 % inverse depth from pixel to pixel, a surface
    # and not a depth edge; a 1 % spread takes it for edges and snaps reads to pixel centres
    n, c = torch.tensor([2.0, 0.0, 1.0], dtype=torch.float64), 3.0
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    rays = torch.linalg.inv(_K()) @ torch.stack([xs.flatten(), ys.flatten(), torch.ones(H * W, dtype=torch.float64)])
    inv = ((n @ rays) / c).reshape(H, W)
    step = (inv[:, 1:] - inv[:, :-1]).abs() / torch.minimum(inv[:, 1:], inv[:, :-1])
    assert 0.014 < step.min() and step.max() < 0.03
    depth = (1.0 / inv).unsqueeze(0)
    g = torch.Generator().manual_seed(3)
    xy = torch.stack([torch.rand(40, generator=g, dtype=torch.float64) * (W - 1),
                      torch.rand(40, generator=g, dtype=torch.float64) * (H - 1)]).unsqueeze(0)
    exact = c / (n @ (torch.linalg.inv(_K()) @ torch.cat([xy[0], torch.ones(1, 40, dtype=torch.float64)])))
    got, at = sample_depth(depth, xy)  # default spread: 5 %
    assert torch.equal(at, xy) and torch.allclose(got[0], exact, rtol=1e-12)
    got, at = sample_depth(depth, xy, max_spread=0.01)
    moved = (at - xy).abs().amax(dim=1)[0] > 1e-6
    assert moved.float().mean() > 0.9 and not torch.allclose(got[0], exact, rtol=1e-3)


def test_round_trip_maps_of_a_translated_camera_by_hand():
    # source at x = 0.5 with the same K: x_src = x - F * 0.5 / d, so fwd = I, fwd_t = (-F/2, 0, 0)
    fwd, fwd_t, back, back_t, kinv = round_trip_maps(_K(), _pose(0.0), _K()[None], _pose(0.5)[None])
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(fwd[0], eye) and torch.allclose(back[0], eye)
    assert fwd_t[0].tolist() == pytest.approx([-F * 0.5, 0.0, 0.0])
    assert back_t[0].tolist() == pytest.approx([F * 0.5, 0.0, 0.0])
    assert torch.allclose(kinv @ _K(), eye)


def _fronto_plane_case(src_scale: float = 1.0):
    """Reference at the origin, source at x = 0.5, fronto-parallel plane z = 2 (source's map scaled)."""
    b, z = 0.5, 2.0
    pix = torch.tensor([[10.0, 28.0, 31.0], [5.0, 12.0, 20.0]], dtype=torch.float64)
    depth_ref = torch.full((3,), z, dtype=torch.float64)
    src = torch.full((1, H, W), z * src_scale, dtype=torch.float64)
    rep = reproject(depth_ref, pix, _K(), _pose(0.0), src, _K()[None], _pose(b)[None])
    return rep, pix, b, z


def test_reproject_exact_plane_round_trip():
    rep, pix, b, z = _fronto_plane_case()
    # the source is shifted by b along x: disparity f b / z = 25 px
    assert torch.allclose(rep.src_xy[0, 0], pix[0] - F * b / z)
    assert torch.allclose(rep.src_xy[0, 1], pix[1])
    # pixel x=10 lands at -15 (outside the source): invalid, errors +inf
    assert rep.valid[0].tolist() == [False, True, True]
    assert math.isinf(rep.reproj_error[0, 0]) and math.isinf(rep.depth_diff[0, 0])
    assert torch.allclose(rep.reproj_error[0, 1:], torch.zeros(2, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(rep.depth_diff[0, 1:], torch.zeros(2, dtype=torch.float64), atol=1e-12)
    # the source's points are the reference's points
    X_ref = torch.linalg.inv(_K()) @ torch.cat([pix, torch.ones(1, 3, dtype=torch.float64)]) * z
    assert torch.allclose(rep.src_points[0, :, 1:], X_ref[:, 1:])


def test_reproject_scaled_source_depth_by_hand():
    rep, pix, b, z = _fronto_plane_case(src_scale=1.01)
    # source sees z' = 2.02: depth difference 1 %, reprojection error f b (1/z - 1/z')
    expect_err = F * b * (1 / z - 1 / (1.01 * z))
    assert rep.depth_diff[0, 1:].tolist() == pytest.approx([0.01, 0.01], rel=1e-9)
    assert rep.reproj_error[0, 1:].tolist() == pytest.approx([expect_err] * 2, rel=1e-9)


def _rep(err, ddiff):
    err = torch.tensor(err, dtype=torch.float64)
    ddiff = torch.tensor(ddiff, dtype=torch.float64)
    S, N = err.shape
    return Reprojection(torch.zeros(S, 2, N), torch.zeros(S, 2, N), torch.zeros(S, 3, N), err, ddiff,
                        torch.isfinite(err))


def test_dynamic_agreement_levels():
    # 4 sources, 3 pixels. Level n: err < n/4 px and ddiff < n/1300.
    # pixel 0: two sources at 0.4 px (level 2 passes: 2 >= 2)
    # pixel 1: one source at 0.1 px, two at 0.7 px -> level 2: 1; level 3: 3 >= 3 passes
    # pixel 2: three sources at 0.9 px -> level 3: 0; level 4 (1 px): 3 < 4 -> rejected
    inf = float("inf")
    err = [[0.4, 0.1, 0.9], [0.4, 0.7, 0.9], [5.0, 0.7, 0.9], [inf, 5.0, 5.0]]
    ddiff = [[0.0] * 3] * 4
    keep, agree = dynamic_agreement(_rep(err, ddiff))
    assert keep.tolist() == [True, True, False]
    # agreement reported at the loosest level (n = 4: 1 px)
    assert agree[:, 2].tolist() == [True, True, True, False]
    # the depth test bites: 2/1300 ~ 0.00154
    ddiff = [[0.002, 0.0, 0.0]] * 4
    keep, _ = dynamic_agreement(_rep(err, ddiff))
    assert keep.tolist() == [False, True, False]
    # with fewer than two sources nothing can pass
    keep, _ = dynamic_agreement(_rep([[0.0]], [[0.0]]))
    assert keep.tolist() == [False]


def test_static_agreement_counts_sources():
    err = [[0.5, 0.5], [0.9, 1.5], [2.0, 0.2]]
    ddiff = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.02]]
    keep, agree = static_agreement(_rep(err, ddiff), max_reproj=1.0, max_depth_diff=0.01, min_views=2)
    assert agree.tolist() == [[True, True], [True, False], [False, False]]
    assert keep.tolist() == [True, False]
