"""Hand-checked numbers for the pure pieces of the network."""
from __future__ import annotations

import math

import torch

from mvsrecon.model.cost_volume import projection_4x4, warp_grid
from mvsrecon.model.depth_head import photometric_confidence, regress_depth, similarity_depth, upsample_nearest
from mvsrecon.model.hypotheses import initial_inverse_hypotheses, refined_inverse_hypotheses
from mvsrecon.model.mvsformer import make_proj, pad_image, stage_proj
from mvsrecon.model.regularization import CostUNet3D
from mvsrecon.model.twins import window_padding_bias


def test_initial_hypotheses_are_uniform_in_inverse_depth_far_to_near():
    h = initial_inverse_hypotheses(torch.tensor([1.0]), torch.tensor([2.0]), 3, 2, 4)
    assert h.shape == (1, 3, 2, 4)
    # 1/d = 0.5, 0.75, 1.0
    torch.testing.assert_close(h[0, :, 1, 3], torch.tensor([2.0, 4.0 / 3.0, 1.0]))


def test_refined_hypotheses_center_on_the_estimate_and_upsample():
    prev = torch.tensor([4.0, 2.0, 4.0 / 3.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)  # 1/hyp = .25, .5, .75
    depth = torch.tensor([[[2.0, 2.0], [2.0, 1.0]]])  # u = 1/depth = .5 (and 1 bottom-right)
    h = refined_inverse_hypotheses(depth, prev, 3, 1.0, 4, 4)  # u -+ 1.0 * (0.75 - 0.5)
    assert h.shape == (1, 3, 4, 4)
    torch.testing.assert_close(h[0, :, 0, 0], torch.tensor([4.0, 2.0, 4.0 / 3.0]))  # 1/d = .25, .5, .75
    torch.testing.assert_close(h[0, :, 3, 3], torch.tensor([1 / 0.75, 1.0, 1 / 1.25]))  # around u = 1
    torch.testing.assert_close(1 / h[0, 1, 3, :], torch.tensor([0.5, 2 / 3, 5 / 6, 1.0]))  # align_corners=True


def test_window_bias_reproduces_the_twins_padding_quirk():
    assert window_padding_bias(14, 21, 7, "cpu") is None  # no padding at all
    assert window_padding_bias(14, 20, 7, "cpu") is None  # only right padding: the official mask marks everything
    bias = window_padding_bias(6, 5, 7, "cpu")  # one window, 1 padded row and 2 padded columns
    assert bias.shape == (1, 1, 1, 49, 49)
    real = torch.zeros(7, 7, dtype=torch.bool)
    real[:6, :5] = True
    real = real.flatten()
    b = bias[0, 0, 0]
    assert torch.all(b[real][:, real] == 0) and torch.all(b[~real][:, ~real] == 0)
    assert torch.all(b[real][:, ~real] == -1000) and torch.all(b[~real][:, real] == -1000)


def test_warp_grid_of_the_reference_onto_itself_is_the_identity():
    K = torch.tensor([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([0.3, -0.1, 0.2])
    p = projection_4x4(make_proj(K, T))
    depth = torch.full((1, 2, 24, 32), 1.7)
    grid = warp_grid(p, torch.inverse(p), depth, 24, 32).reshape(1, 2, 24, 32, 2)
    torch.testing.assert_close(grid[0, 1, 5, 7], torch.tensor([7 / 15.5 - 1, 5 / 11.5 - 1]), atol=1e-5, rtol=0)


def test_warp_grid_follows_a_sideways_baseline():
    """A source shifted by b along the reference's x sees a point at depth z shifted by -f b / z pixels
    (the reference is rotated and moved in the world, so that a wrong composition order fails)."""
    K = torch.tensor([[40.0, 0, 20.0], [0, 40.0, 10.0], [0, 0, 1]])
    c, s = math.cos(0.5), math.sin(0.5)
    ref_T = torch.tensor([[c, 0, s, 0.2], [0, 1, 0, -0.3], [-s, 0, c, 0.4], [0, 0, 0, 1]])
    shift = torch.eye(4)
    shift[0, 3] = -0.1  # camera at x = +0.1 of the reference's frame
    ref = projection_4x4(make_proj(K, ref_T))
    src = projection_4x4(make_proj(K, shift @ ref_T))
    grid = warp_grid(src, torch.inverse(ref), torch.full((1, 1, 21, 41), 2.0), 21, 41).reshape(1, 21, 41, 2)
    x_src = (grid[0, 10, 20, 0] + 1) * 20  # back to pixels
    torch.testing.assert_close(x_src, torch.tensor(20.0 - 40 * 0.1 / 2.0), atol=1e-4, rtol=0)


def test_depth_head():
    logits = torch.tensor([0.0, 1.0, 3.0]).view(1, 3, 1, 1)
    hyps = torch.tensor([3.0, 2.0, 1.0]).view(1, 3, 1, 1)
    p = torch.softmax(logits * 2.0, 1)
    torch.testing.assert_close(regress_depth(logits, hyps, 2.0), (p * hyps).sum(1))
    torch.testing.assert_close(photometric_confidence(torch.softmax(logits, 1)), torch.softmax(logits, 1).max(1)[0])
    assert similarity_depth(torch.tensor([0.1, 0.9, 0.2]).view(1, 3, 1, 1), hyps).item() == 2.0
    assert upsample_nearest(torch.arange(4.0).view(1, 2, 2), (4, 4))[0, 3, 1].item() == 2.0


def test_padding_and_stage_projections():
    x = torch.arange(2 * 3 * 65 * 70, dtype=torch.float32).view(2, 3, 65, 70)
    p = pad_image(x)
    assert p.shape == (2, 3, 128, 128) and torch.equal(p[..., :65, :70], x)
    assert torch.equal(p[..., 127, 127], x[..., 64, 69])  # edge replicated
    y = torch.zeros(1, 3, 128, 192)
    assert pad_image(y) is y
    proj = make_proj(torch.tensor([[80.0, 0, 40], [0, 80, 30], [0, 0, 1]]), torch.eye(4))
    s1 = stage_proj(proj, 1)
    assert s1[0, 1, 0, 0].item() == 10.0 and s1[0, 1, 1, 2].item() == 3.75 and s1[0, 1, 2, 2].item() == 1.0
    assert stage_proj(proj, 4) is proj


def test_unets_keep_the_volume_shape():
    with torch.no_grad():
        for strided, D in ((True, 16), (False, 4)):
            net = CostUNet3D(8, 8, strided_depth=strided).eval()
            v = torch.randn(1, 8, D, 16, 24)
            out = net(v)
            assert out.shape == (1, D, 16, 24)
            import mvsrecon.model.layers as layers
            layers.FAST_PATH = False
            try:
                slow = net(v)
            finally:
                layers.FAST_PATH = True
            torch.testing.assert_close(out, slow, rtol=1e-4, atol=1e-4)  # the oneDNN path agrees


def test_attention_in_query_chunks_equals_one_pass(monkeypatch):
    import mvsrecon.model.transformer as tr

    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, 50, 8, generator=g) for _ in range(3))
    bias = torch.randn(1, 3, 50, 50, generator=g)
    whole, first = tr.attend(q, k, v, 0.3, bias, first_row=True)
    monkeypatch.setattr(tr, "ATTENTION_CHUNK_ELEMENTS", 2 * 3 * 7 * 50)  # 7 query rows per chunk
    chunked, first_c = tr.attend(q, k, v, 0.3, bias, first_row=True)
    torch.testing.assert_close(chunked, whole, rtol=0, atol=1e-6)
    torch.testing.assert_close(first_c, torch.softmax(q[..., :1, :] @ k.transpose(-2, -1) * 0.3 + bias[..., :1, :], -1)[..., 0, :])
    torch.testing.assert_close(first_c, first)
