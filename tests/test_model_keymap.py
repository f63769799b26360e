"""The official-key table: complete, one-to-one, shape-preserving; strict loading names every problem."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from mvsrecon.errors import WeightsError
from mvsrecon.model import build_mvsformer, load_official_state_dict, official_to_ours, ours_to_official

PARITY_DIR = Path(os.environ.get("MVSRECON_PARITY_DIR", Path(__file__).resolve().parents[1].parent / "shared" / "parity"))
VARIANTS = [("mvsformer", "twins"), ("mvsformer-p", "dino")]


def _manifest(official: str) -> list[dict]:
    path = PARITY_DIR / f"mvsformer_{official}_manifest.json"
    if not path.is_file():
        pytest.skip(f"manifest not found: {path}")
    return json.loads(path.read_text())["tensors"]


@pytest.fixture(scope="module")
def models():
    return {v: build_mvsformer(v) for v, _ in VARIANTS}


def _fake_official(manifest: list[dict]) -> dict[str, torch.Tensor]:
    dtypes = {"float32": torch.float32, "int64": torch.int64}
    return {t["key"]: torch.zeros(t["shape"], dtype=dtypes[t["dtype"]]) for t in manifest}


@pytest.mark.parametrize("variant,official", VARIANTS)
def test_every_manifest_key_maps_to_one_parameter_of_the_same_shape_and_back(models, variant, official):
    manifest = _manifest(official)
    ours = models[variant].state_dict()
    mapped = official_to_ours(_fake_official(manifest), variant)
    assert len(mapped) == len(manifest)  # no two official keys land on the same name
    assert set(mapped) == set(ours)  # every parameter/buffer of ours is covered, nothing else
    for t in manifest:
        name = official_to_ours({t["key"]: torch.zeros(0)}, variant)
        (our_key,) = name
        assert list(ours[our_key].shape) == t["shape"], t["key"]
    back = ours_to_official(mapped, variant)
    assert list(back) == [t["key"] for t in manifest]  # the inverse restores the official names, in order


@pytest.mark.parametrize("variant,official", VARIANTS)
def test_our_names_explain_themselves_and_aliases_share_the_table(models, variant, official):
    sd = models[variant].state_dict()
    assert not any(".bn" in k or ".vis." in k or "cost_reg" in k or "fusions" in k for k in sd)  # no official names
    assert list(ours_to_official(sd, official)) == list(ours_to_official(sd, variant))


@pytest.mark.parametrize("variant,official", VARIANTS)
def test_strict_load_accepts_the_official_layout_with_ddp_prefix(models, variant, official):
    sd = _fake_official(_manifest(official))
    sd = {f"module.{k}": v + 0.5 if v.is_floating_point() else v for k, v in sd.items()}
    model = build_mvsformer(variant)
    load_official_state_dict(model, sd)
    assert torch.all(model.stages[0].regularizer.enc1.down.conv.weight == 0.5)


def test_renamed_key_is_named_in_the_error():
    sd = _fake_official(_manifest("dino"))
    sd["vit.blocks.3.attn.qkv.weights"] = sd.pop("vit.blocks.3.attn.qkv.weight")
    with pytest.raises(WeightsError) as err:
        load_official_state_dict(build_mvsformer("dino"), sd)
    msg = str(err.value)
    assert "vit.blocks.3.attn.qkv.weights" in msg and "unexpected" in msg
    assert "vit.blocks.3.attn.qkv.weight" in msg and "missing" in msg


def test_wrong_shape_is_named_in_the_error():
    sd = _fake_official(_manifest("twins"))
    sd["fusions.2.cost_reg.prob.weight"] = torch.zeros(1, 8, 3, 3, 3)
    with pytest.raises(WeightsError) as err:
        load_official_state_dict(build_mvsformer("twins"), sd)
    assert "fusions.2.cost_reg.prob.weight" in str(err.value) and "(1, 8, 1, 1, 1)" in str(err.value)


def test_other_variants_checkpoint_gets_a_hint():
    sd = _fake_official(_manifest("dino"))
    with pytest.raises(WeightsError) as err:
        load_official_state_dict(build_mvsformer("mvsformer"), sd)
    assert "mvsformer-p" in err.value.fix


def test_unknown_key_in_official_to_ours():
    with pytest.raises(WeightsError, match="no_such_module"):
        official_to_ours({"no_such_module.weight": torch.zeros(1)}, "mvsformer")
