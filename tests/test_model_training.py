"""Training mode is the official training cascade: one feature batch of every view, hard-argmax depth,
gradients reach every trained parameter, the DINO ViT of MVSFormer-P stays frozen."""
from __future__ import annotations

import pytest
import torch

from mvsrecon.errors import InputError
from mvsrecon.model import build_mvsformer

from test_model_streaming import _scene

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("variant", ["mvsformer", "mvsformer-p"])
def test_training_forward_batches_the_views_takes_the_argmax_and_backpropagates(variant):
    torch.manual_seed(0)
    model = build_mvsformer(variant).train()
    images, projs = _scene(2, 64, 128)
    imgs = torch.stack([im[0] for im in images]).unsqueeze(0)  # 1,3,3,64,128
    proj = {}
    for s in range(1, 5):
        p = torch.cat(projs).unsqueeze(0).clone()
        p[:, :, 1, :2, :] *= 2.0 ** (s - 4)
        proj[f"stage{s}"] = p
    norm = next(m for m in model.features.encoder.modules() if isinstance(m, torch.nn.BatchNorm2d))
    out = model(imgs, proj, torch.linspace(1.0, 2.5, 192).unsqueeze(0), tmp=1.0)
    assert int(norm.num_batches_tracked) == 1  # the three views went through the features as one batch
    assert norm.running_mean.shape == (norm.num_features,) and "sim_depth" not in out["stage1"]
    for s in range(1, 5):
        o = out[f"stage{s}"]
        want = torch.gather(o["depth_values"], 1, o["prob_volume_pre"].argmax(1, keepdim=True)).squeeze(1)
        assert torch.equal(o["depth"], want)  # the hypothesis of the largest logit, as the official training code
    sum(out[f"stage{s}"]["prob_volume_pre"].logsumexp(1).mean() for s in range(1, 5)).backward()
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert all("unused_" in n for n in no_grad), no_grad  # only the ImageNet head of Twins is idle
    if variant == "mvsformer-p":
        assert not any(p.requires_grad or p.grad is not None for p in model.features.dino.parameters())
    with pytest.raises(InputError, match="multiples of 64"):
        model(imgs[..., :96], proj, torch.linspace(1.0, 2.5, 192).unsqueeze(0))
