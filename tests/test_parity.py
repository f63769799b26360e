"""Parity with the official MVSFormer code (reference tensors in ../shared/parity, see its README).

For every ``*_case*.npz`` in ``$MVSRECON_PARITY_DIR`` (default ``../shared/parity``): build the
variant, load the synthetic weights that ``make_weights.py`` regenerates (checking the global
sha256 first), run the official call signature with ``tmps`` and with ``alt_tmps``, and compare
every output and intermediate the file holds with the README's tolerances. Cases differ in
size, view count, range, poses and weight seed; nothing here assumes the ones we have.

``MVSRECON_TEST_DEVICE=cuda`` runs the same comparison on the GPU (float32, TF32 off). The reduced
precisions (bf16, fp16 autocast) are held to their own depth-error bounds against the fp32 outputs.
"""
from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from mvsrecon.model import DebugRecord, build_mvsformer, load_official_state_dict

PARITY_DIR = Path(os.environ.get("MVSRECON_PARITY_DIR", Path(__file__).resolve().parents[1].parent / "shared" / "parity"))
CASES = sorted(PARITY_DIR.glob("*_case*.npz"))
DEVICE = os.environ.get("MVSRECON_TEST_DEVICE", "cpu")


def _device() -> torch.device:
    dev = torch.device(DEVICE)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            pytest.skip("MVSRECON_TEST_DEVICE=cuda but no CUDA device")
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    return dev


def _make_weights():
    spec = importlib.util.spec_from_file_location("make_weights", PARITY_DIR / "make_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def parity_failure(key: str, got: np.ndarray, ref: np.ndarray, R: float) -> str | None:
    """None if ``got`` is within the README tolerance for ``key``, else a description of the miss."""
    got, ref = np.asarray(got, np.float64), ref.astype(np.float64)
    if got.shape != ref.shape:
        return f"{key}: shape {got.shape} != {ref.shape}"
    if not np.isfinite(got).all():
        return f"{key}: non-finite values"
    d, S, name = np.abs(got - ref), np.abs(ref).max(), key.split("/")[-1]
    if name in ("depth", "refined_depth", "depth_values"):
        ok = d.max() <= 1e-3 * R and d.mean() <= 2e-5 * R
    elif name == "sim_depth":
        ok = (d > 1e-3 * R).mean() <= 1e-2
    elif name in ("photometric_confidence", "prob_volume"):
        ok = d.mean() <= 1e-4 and (d > 1e-3).mean() <= 1e-2
    elif name == "prob_volume_pre":
        ok = d.mean() <= 3e-5 * S and (d > 1e-3 * S).mean() <= 1e-2
    elif name in ("stage2_vis_weight", "stage3_vis_weight"):
        ok = d.mean() <= 1e-4 * S and (d > 1e-3 * S).mean() <= 1e-2
    else:  # the other inter/* arrays
        ok = d.max() <= 1e-4 * S
    if ok:
        return None
    return f"{key}: max {d.max():.3g} mean {d.mean():.3g} (R {R:.4g}, S {S:.4g})"


def intermediates(record: DebugRecord) -> dict[str, torch.Tensor]:
    """Our recorded tensors under the npz's ``inter/*`` names (reference view = first recorded)."""
    t = record.tensors
    out = {
        "inter/encoder_conv21_ref": t["encoder_conv21"][0],
        "inter/encoder_conv31_ref": t["encoder_conv31"][0],
        "inter/decoder_vit_ref": t["decoder_vit"][0],
    }
    for s in (1, 2, 3, 4):
        out[f"inter/features_stage{s}_allviews"] = torch.cat(t[f"features_stage{s}"])  # V,C,h,w in view order
        out[f"inter/stage{s}_vis_weight"] = t[f"stage{s}_vis_weight"][0]  # 1,V-1,h,w
        out[f"inter/stage{s}_cost_volume"] = t[f"stage{s}_cost_volume"][0]  # 1,G,D,h,w
    for i in range(4):
        if f"twins_stage{i + 1}" in t:
            out[f"inter/twins_stage{i + 1}_ref"] = t[f"twins_stage{i + 1}"][0]
    if "dino_tokens" in t:
        out["inter/dino_tokens_ref"] = t["dino_tokens"][0]
        out["inter/dino_last_attn_cls_ref"] = t["dino_last_attn_cls"][0]
    return out


def _lookup(out: dict, key: str) -> torch.Tensor:
    return out[key] if "/" not in key else out[key.split("/")[0]][key.split("/")[1]]


def run_case(path: Path) -> list[str]:
    """Every parity failure of one case (empty when it passes)."""
    torch.set_num_threads(2)
    mw = _make_weights()
    z = np.load(path)
    variant = json.loads(str(z["meta_json"]))["variant"]
    sd = mw.make_state_dict(str(PARITY_DIR / f"mvsformer_{variant}_manifest.json"), int(z["weight_seed"]))
    assert mw.checksums(sd)["global_sha256"] == str(z["weights_global_sha256"]), "regenerated weights differ"
    dev = _device()
    model = build_mvsformer(variant)
    load_official_state_dict(model, sd)
    model.eval().to(dev)
    imgs, dv = torch.from_numpy(z["imgs"]).to(dev), torch.from_numpy(z["depth_values"]).to(dev)
    proj = {f"stage{s}": torch.from_numpy(z[f"proj_matrices/stage{s}"]).to(dev) for s in range(1, 5)}
    R = float(dv[0, -1] - dv[0, 0])
    failures, checked = [], set()
    for prefix, tmps in (("", z["tmps"]), ("alt/", z["alt_tmps"])):
        record = DebugRecord()
        with torch.no_grad():
            out = model(imgs, proj, dv, tmp=tmps.tolist(), debug=record if not prefix else None)
        for key in z.files:
            k = key[len(prefix):]
            if key.startswith("alt/") != bool(prefix):
                continue
            if k.startswith("stage") or k in ("refined_depth", "photometric_confidence"):
                got = _lookup(out, k).cpu().numpy()
            elif not prefix and k.startswith("inter/"):
                ours = intermediates(record)
                if k not in ours:
                    failures.append(f"{key}: not recorded by our model")
                    continue
                got = ours[k].cpu().numpy()
            else:
                continue
            checked.add(key)
            msg = parity_failure(key, got, z[key], R)
            if msg:
                failures.append(msg)
    expected = {k for k in z.files if k.startswith(("stage", "alt/", "inter/")) or k in ("refined_depth",
                                                                                          "photometric_confidence")}
    missing = expected - checked
    assert not missing, f"arrays not compared: {sorted(missing)}"
    return failures


@pytest.mark.skipif(not CASES, reason=f"no parity cases in {PARITY_DIR}")
@pytest.mark.parametrize("path", CASES, ids=lambda p: p.name)
def test_parity(path: Path):
    failures = run_case(path)
    assert not failures, "\n".join(failures)


@pytest.mark.skipif(not CASES, reason=f"no parity cases in {PARITY_DIR}")
def test_parity_catches_a_wrong_layer(monkeypatch):
    """The comparison must fail when one layer is wrong: BatchNorm eps 1e-3 in the visibility CNNs."""
    import mvsrecon.model.cost_volume as cv

    original = cv.VisibilityNet.__init__

    def broken(self):
        original(self)
        for m in self.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eps = 1e-3

    monkeypatch.setattr(cv.VisibilityNet, "__init__", broken)
    failures = run_case(CASES[0])
    assert failures, "a wrong BatchNorm eps went unnoticed"


PRECISION_TOLERANCE = {
    # precision: (median, 99th percentile, share of pixels above 1 %) of |depth - fp32| / fp32 (bench/README.md)
    "bf16": (5e-3, 6e-2, 0.25),
    "fp16": (1e-3, 1e-2, 5e-3),
}


def depth_error(got: np.ndarray, ref: np.ndarray) -> tuple[float, float, float]:
    """(median, 99th percentile, share above 1 %) of the relative depth error of ``got`` against ``ref``."""
    rel = np.abs(got.astype(np.float64) - ref) / np.abs(ref)
    return float(np.median(rel)), float(np.quantile(rel, 0.99)), float((rel > 0.01).mean())


@pytest.mark.skipif(not CASES, reason=f"no parity cases in {PARITY_DIR}")
@pytest.mark.parametrize("precision", [  # fp16 is CUDA's default; on most CPUs it is emulated (slow)
    "bf16", pytest.param("fp16", marks=pytest.mark.slow if DEVICE == "cpu" else ())])
@pytest.mark.parametrize("path", CASES, ids=lambda p: p.name)
def test_reduced_precision_depth_within_its_tolerance(path: Path, precision: str):
    """Autocast (the feature networks and the U-Nets; softmax and regression stay fp32) against the
    official fp32 depth, with the bounds that bench/README.md states for each precision."""
    from mvsrecon.depth.mvsformer import PRECISIONS

    torch.set_num_threads(2)
    mw = _make_weights()
    z = np.load(path)
    variant = json.loads(str(z["meta_json"]))["variant"]
    model = build_mvsformer(variant)
    load_official_state_dict(model, mw.make_state_dict(str(PARITY_DIR / f"mvsformer_{variant}_manifest.json"),
                                                       int(z["weight_seed"])))
    dev = _device()
    model.eval().to(dev)
    proj = {f"stage{s}": torch.from_numpy(z[f"proj_matrices/stage{s}"]).to(dev) for s in range(1, 5)}
    with torch.no_grad():
        out = model(torch.from_numpy(z["imgs"]).to(dev), proj, torch.from_numpy(z["depth_values"]).to(dev),
                    tmp=z["tmps"].tolist(), autocast_dtype=PRECISIONS[precision])
    assert out["refined_depth"].dtype == torch.float32
    got = depth_error(out["refined_depth"].cpu().numpy(), z["refined_depth"])
    bound = PRECISION_TOLERANCE[precision]
    assert all(g <= b for g, b in zip(got, bound)), f"{precision} on {dev}: median, p99, >1 % = {got}, bound {bound}"
