"""Differential test against the official MVSFormer code, where a checkout of it is available.

The parity files fix a few inputs; this test runs the official code itself (read-only checkout
at ``$MVSFORMER_REF``, default /work/ref/MVSFormer) on inputs the files do not cover: sizes
that take the Twins window-mask quirk, a moved reference camera, one and four source views.
Its optional imports (timm, torchvision, omegaconf) are replaced by minimal stand-ins written
to ``tmp_path`` (only timm's ``Block`` constructor and three helpers are used by the code run
here). Skipped when the checkout or the parity weights are missing.
"""
from __future__ import annotations

import importlib
import importlib.util
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mvsrecon.model import build_mvsformer, load_official_state_dict

from test_parity import PARITY_DIR, _make_weights, parity_failure

REF = Path(os.environ.get("MVSFORMER_REF", "/work/ref/MVSFormer"))

_TIMM_LAYERS = '''
import collections.abc, torch, torch.nn as nn
from itertools import repeat
def to_2tuple(x):
    return x if isinstance(x, collections.abc.Iterable) else tuple(repeat(x, 2))
class DropPath(nn.Module):
    def __init__(self, drop_prob=None):
        super().__init__(); self.drop_prob = drop_prob
    def forward(self, x):
        return x
def trunc_normal_(tensor, mean=0., std=1., a=-2., b=2.):
    with torch.no_grad():
        return tensor.normal_(mean, std).clamp_(a, b)
'''
_TIMM_VIT = '''
import torch.nn as nn
from .layers import DropPath
class Mlp(nn.Module):
    def __init__(self, in_features, hidden_features=None, act_layer=nn.GELU, drop=0.):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features); self.act = act_layer()
        self.fc2 = nn.Linear(hidden_features, in_features); self.drop = nn.Dropout(drop)
    def forward(self, x):
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))
class Block(nn.Module):  # timm 0.4 signature; gvt.GroupBlock replaces attn and forward
    def __init__(self, dim, num_heads, mlp_ratio=4., qkv_bias=False, qk_scale=None, drop=0., attn_drop=0.,
                 drop_path=0., act_layer=nn.GELU, norm_layer=nn.LayerNorm):
        super().__init__()
        self.norm1 = norm_layer(dim)
        self.attn = nn.Identity()
        self.drop_path = DropPath(drop_path) if drop_path > 0. else nn.Identity()
        self.norm2 = norm_layer(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), act_layer=act_layer, drop=drop)
'''


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    if not (REF / "models" / "mvsformer_model.py").is_file() or not (PARITY_DIR / "make_weights.py").is_file():
        pytest.skip("official MVSFormer checkout or parity weights not found")
    shim = tmp_path_factory.mktemp("shim")
    (shim / "timm" / "models").mkdir(parents=True)
    (shim / "timm" / "__init__.py").write_text("")
    (shim / "timm" / "models" / "__init__.py").write_text("")
    (shim / "timm" / "models" / "layers.py").write_text(_TIMM_LAYERS)
    (shim / "timm" / "models" / "vision_transformer.py").write_text(_TIMM_VIT)
    (shim / "torchvision").mkdir()
    (shim / "torchvision" / "__init__.py").write_text("")
    (shim / "torchvision" / "utils.py").write_text("")
    (shim / "omegaconf.py").write_text("OmegaConf = None\n")
    if importlib.util.find_spec("yaml") is None:
        (shim / "yaml.py").write_text("")
    saved_path, saved_mods = list(sys.path), set(sys.modules)
    sys.path[:0] = [str(shim), str(REF)]
    try:
        module = importlib.import_module("models.mvsformer_model")
        yield module
    finally:
        sys.path[:] = saved_path
        for name in set(sys.modules) - saved_mods:
            if name.split(".")[0] in ("models", "timm", "torchvision", "omegaconf", "utils", "yaml"):
                del sys.modules[name]


def _inputs(V: int, H: int, W: int, seed: int):
    """Smooth random images, a moved reference camera and sources around it, a range not starting at 1."""
    g = torch.Generator().manual_seed(seed)
    imgs = torch.nn.functional.interpolate(torch.randn(1 * V, 3, H // 8, W // 8, generator=g), (H, W),
                                           mode="bicubic", align_corners=False).reshape(1, V, 3, H, W)
    K = np.array([[0.9 * W, 0, W / 2 - 0.3], [0, 0.9 * W, H / 2 + 0.2], [0, 0, 1]], np.float32)
    proj = np.zeros((1, V, 2, 4, 4), np.float32)
    for v in range(V):
        a, yaw = 2 * math.pi * v / max(1, V - 1), 0.0 if v == 0 else 0.08 * math.cos(2 * math.pi * v / (V - 1))
        T = np.eye(4, dtype=np.float32)
        T[:3, :3] = [[math.cos(yaw + 0.2), 0, math.sin(yaw + 0.2)], [0, 1, 0], [-math.sin(yaw + 0.2), 0,
                                                                                 math.cos(yaw + 0.2)]]
        T[:3, 3] = [0.3 + (0 if v == 0 else 0.15 * math.cos(a)), -0.2 + (0 if v == 0 else 0.1 * math.sin(a)), 0.5]
        proj[0, v, 0], proj[0, v, 1, :3, :3] = T, K
    stages = {}
    for s in range(1, 5):
        p = proj.copy()
        p[:, :, 1, :2, :] *= 2.0 ** (s - 4)
        stages[f"stage{s}"] = torch.from_numpy(p)
    dv = torch.from_numpy(np.arange(2.0, 2.0 + 191.5 * 0.02, 0.02, dtype=np.float32)[None])
    return imgs, stages, dv


@pytest.mark.parametrize("variant,V,H,W,seed", [
    ("twins", 3, 128, 448, 3),  # 1/8 grid 16x56: Twins windows pad rows only -> the official mask marks nothing
    ("twins", 2, 192, 128, 4),  # one source, portrait
    ("dino", 5, 128, 192, 5),  # four sources
])
def test_matches_the_official_code(official, variant, V, H, W, seed):
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # small inputs: one thread avoids OpenMP stalls on a busy machine
    try:
        mw = _make_weights()
        manifest = json.loads((PARITY_DIR / f"mvsformer_{variant}_manifest.json").read_text())
        sd = mw.make_state_dict(manifest, seed)
        args = manifest["arch_args"]
        args["vit_args"]["vit_path"] = str(PARITY_DIR / "no-such-file")
        cls = official.TwinMVSNet if variant == "twins" else official.DINOMVSNet
        theirs = cls(args).eval()
        theirs.load_state_dict(sd, strict=True)
        ours = load_official_state_dict(build_mvsformer(variant), sd)
        imgs, proj, dv = _inputs(V, H, W, seed)
        R = float(dv[0, -1] - dv[0, 0])
        with torch.no_grad():
            want = theirs(imgs, proj, dv, tmp=[5.0, 2.5, 1.5, 1.0])
            got = ours(imgs, proj, dv, tmp=[5.0, 2.5, 1.5, 1.0])
    finally:
        torch.set_num_threads(before)
    failures = []
    for s in range(1, 5):
        for name in ("depth", "photometric_confidence", "sim_depth", "prob_volume", "prob_volume_pre", "depth_values"):
            msg = parity_failure(f"stage{s}/{name}", got[f"stage{s}"][name].numpy(), want[f"stage{s}"][name].numpy(), R)
            failures += [msg] if msg else []
    for name in ("refined_depth", "photometric_confidence"):
        msg = parity_failure(name, got[name].numpy(), want[name].numpy(), R)
        failures += [msg] if msg else []
    assert not failures, "\n".join(failures)
