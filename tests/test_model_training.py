"""Training mode: gradients reach every trained parameter; the DINO ViT of MVSFormer-P stays frozen."""
from __future__ import annotations

import pytest
import torch

from mvsrecon.model import build_mvsformer

from test_model_streaming import _scene


@pytest.mark.parametrize("variant", ["mvsformer", "mvsformer-p"])
def test_backward_reaches_the_trained_parameters(variant):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        model = build_mvsformer(variant).train()
        images, projs = _scene(2, 64, 128)
        imgs = torch.stack([im[0] for im in images]).unsqueeze(0)  # 1,3,3,64,128
        proj = {}
        for s in range(1, 5):
            p = torch.cat(projs).unsqueeze(0).clone()
            p[:, :, 1, :2, :] *= 2.0 ** (s - 4)
            proj[f"stage{s}"] = p
        out = model(imgs, proj, torch.linspace(1.0, 2.5, 192).unsqueeze(0), tmp=1.0)
        assert "sim_depth" not in out["stage1"]  # eval-only output
        hyps = out["stage4"]["depth_values"]
        assert torch.all((out["stage4"]["depth"].unsqueeze(1) == hyps).any(1))  # argmax depth in training
        loss = sum(out[f"stage{s}"]["prob_volume"].amax(1).mean() for s in range(1, 5))
        loss.backward()
    finally:
        torch.set_num_threads(before)
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert all("unused_" in n for n in no_grad), no_grad  # only the ImageNet head of Twins is idle
    if variant == "mvsformer-p":
        assert not any(p.requires_grad for p in model.features.dino.parameters())
