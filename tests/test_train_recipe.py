"""The recipe pieces: configs and presets, parameter groups and schedule, colour augmentation, drop-path."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mvsrecon.errors import InputError
from mvsrecon.model import build_mvsformer
from mvsrecon.model.twins import DropPath, install_drop_path
from mvsrecon.train.augment import (Jitter, adjust_brightness, adjust_contrast, adjust_hue, adjust_saturation,
                                    apply_jitter, draw_jitter)
from mvsrecon.train.config import PRESETS, AugmentConfig, OptimConfig, load_config
from mvsrecon.train.schedule import WarmupCosine, build_optimizer, build_scheduler, parameter_groups


pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- configs

def test_presets_follow_the_official_configs():
    twins = load_config("dtu-mvsformer", {"data.root": "/d"})
    assert (twins.variant, twins.data.kind, twins.data.num_src, twins.scales.batch_size) == ("mvsformer", "dtu", 4, 8)
    assert (twins.optim.lr, twins.optim.vit_lr, twins.optim.weight_decay) == (1e-3, 3e-5, 0.01)
    assert (twins.optim.warmup_steps, twins.optim.min_lr_ratio, twins.epochs) == (500, 0.01, 15)
    assert twins.scales.sub_batch["896"] == 1 and twins.scales.order == "cycle" and len(twins.scales.sizes) == 25
    assert twins.augment.brightness == 0.2 and twins.augment.hue == 0.05 and twins.augment.gamma == (0.9, 1.1)
    dino = load_config("dtu-mvsformer-p", {"data.root": "/d"})
    assert dino.variant == "mvsformer-p" and dino.scales.sub_batch["1024"] == 2
    blended = load_config("blended-mvsformer", {"data.root": "/d"})
    assert (blended.optim.lr, blended.optim.vit_lr, blended.optim.min_lr_ratio, blended.epochs) == (2e-4, 1e-5,
                                                                                                    0.005, 10)
    assert blended.scales.sub_batch["640"] == 2 and blended.data.min_resize == 0.375
    assert set(PRESETS) >= {"dtu-mvsformer", "dtu-mvsformer-p", "blended-mvsformer", "synthetic"}


def test_config_files_and_overrides_are_strict(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('variant = "dino"\nepochs = 2\n[data]\nkind = "blended"\nroot = "/b"\n[optim]\nlr = 5e-4\n'
                    '[scales]\nbatch_size = 2\n[scales.sub_batch]\n"64" = 2\n')
    conf = load_config(toml, ["optim.warmup_steps=10", "scales.sizes=[[64,128]]", "data.scans=a.txt"])
    assert (conf.variant, conf.epochs, conf.data.kind, conf.optim.lr, conf.optim.warmup_steps) == \
        ("mvsformer-p", 2, "blended", 5e-4, 10)
    assert conf.scales.sizes == [[64, 128]] and conf.data.scans == "a.txt" and conf.data.num_src == 4
    assert conf.scales.sub_batch == {"64": 2}  # a table value replaces the default table whole
    js = tmp_path / "run.json"
    js.write_text(json.dumps({"data": {"root": "/x", "num_src": 6}}))
    assert load_config(js).data.num_src == 6
    with pytest.raises(InputError, match="unknown training option.*optim.learning_rate"):
        load_config("synthetic", {"data.root": "/x", "optim.learning_rate": 1})
    with pytest.raises(InputError, match="neither a preset nor a config file"):
        load_config("no-such-preset")
    with pytest.raises(InputError, match="no dataset folder"):
        load_config("synthetic")
    with pytest.raises(InputError, match="key=value"):
        load_config("synthetic", ["data.root"])
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(InputError, match="not valid JSON"):
        load_config(tmp_path / "bad.json")


# ----------------------------------------------------------------------------- optimiser

def test_warmup_then_cosine_matches_the_official_formula():
    f = WarmupCosine(500, 10000, 0.01)
    assert f(0) == 0.0 and f(250) == 0.5 and f(500) == pytest.approx(1.0)
    mid = 500 + (10000 - 500) // 2
    assert f(mid) == pytest.approx(0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * (mid - 500) / 9500)))
    assert f(10000) == pytest.approx(0.01) and f(20000) == pytest.approx(0.01)


def test_parameter_groups_split_the_twins_backbone_from_the_rest():
    model = build_mvsformer("mvsformer")
    groups = parameter_groups(model, OptimConfig())
    vit, cnn = groups
    assert (vit["name"], vit["lr"], vit["weight_decay"]) == ("vit", 3e-5, 0.01)
    assert (cnn["name"], cnn["lr"], cnn["weight_decay"]) == ("cnn", 1e-3, 0.0)
    names = {id(p): n for n, p in model.named_parameters()}
    assert all(names[id(p)].startswith("features.twins.") for p in vit["params"])
    assert not any(names[id(p)].startswith("features.twins.") for p in cnn["params"])
    assert any(names[id(p)].startswith("features.vit_decoder.") for p in cnn["params"])  # decoder: CNN group
    assert len(vit["params"]) + len(cnn["params"]) == len(list(model.parameters()))
    opt = build_optimizer(model, OptimConfig())
    sched = build_scheduler(opt, OptimConfig(warmup_steps=4), total_steps=20)
    assert isinstance(opt, torch.optim.AdamW) and [g["lr"] for g in opt.param_groups] == [0.0, 0.0]
    opt.step()
    sched.step()
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([3e-5 / 4, 1e-3 / 4])


def test_mvsformer_p_trains_no_dino_parameter():
    model = build_mvsformer("mvsformer-p")
    groups = parameter_groups(model, OptimConfig())
    assert [g["name"] for g in groups] == ["cnn"]
    dino = {id(p) for p in model.features.dino.parameters()}
    assert not dino & {id(p) for p in groups[0]["params"]}
    assert sum(p.numel() for p in groups[0]["params"]) < 6e6


# ----------------------------------------------------------------------------- augmentation

def test_colour_operations():
    rng = np.random.default_rng(0)
    img = rng.uniform(0.1, 0.8, (6, 7, 3)).astype(np.float32)
    assert np.allclose(adjust_brightness(img, 1.1), np.clip(img * 1.1, 0, 1))
    c = adjust_contrast(img, 0.9)
    grey_mean = (img @ np.array([0.299, 0.587, 0.114])).mean()
    assert np.allclose(c, img * 0.9 + 0.1 * grey_mean, atol=1e-6)
    grey = np.repeat(img[..., :1], 3, axis=2)
    assert np.allclose(adjust_saturation(grey, 1.1), grey, atol=1e-6)
    assert np.allclose(adjust_hue(grey, 0.05), grey, atol=1e-5)
    red = np.zeros((1, 1, 3), np.float32)
    red[..., 0] = 1.0
    assert np.allclose(adjust_hue(red, 0.5), [[[0.0, 1.0, 1.0]]], atol=1e-5)
    out = apply_jitter((img * 255).astype(np.uint8), Jitter((0, 1, 2, 3), 1.0, 1.0, 1.0, 0.0, 2.0))
    assert np.allclose(out, ((img * 255).astype(np.uint8) / 255.0) ** 2, atol=1e-6)


def test_jitter_factors_stay_in_the_paper_ranges():
    conf = AugmentConfig()
    rng = np.random.default_rng(1)
    draws = [draw_jitter(conf, rng) for _ in range(300)]
    for name, lo, hi in (("brightness", 0.8, 1.2), ("contrast", 0.9, 1.1), ("saturation", 0.9, 1.1),
                         ("hue", -0.05, 0.05), ("gamma", 0.9, 1.1)):
        v = np.array([getattr(d, name) for d in draws])
        assert v.min() >= lo and v.max() <= hi and v.max() - v.min() > 0.8 * (hi - lo)
    assert len({d.order for d in draws}) > 12


# ----------------------------------------------------------------------------- stochastic depth

def test_drop_path_hooks_rise_to_0_2_and_only_act_in_training():
    model = build_mvsformer("mvsformer")
    handles = install_drop_path(model.features.twins)
    assert len(handles) == 2 * 18
    rates = [h for b in model.features.twins.stages for blk in b.blocks
             for h in blk.attn._forward_hooks.values()]
    assert rates[0].rate == 0.0 and rates[-1].rate == pytest.approx(0.2)
    hook = DropPath(0.5)
    lin = torch.nn.Linear(2, 2)
    x = torch.ones(1000, 1, 2)
    lin.train()
    y = hook(lin, (x,), x)
    kept = (y[:, 0, 0] != 0).float().mean().item()
    assert 0.4 < kept < 0.6 and torch.all((y == 0) | (y == 2.0))
    lin.eval()
    assert hook(lin, (x,), x) is x
