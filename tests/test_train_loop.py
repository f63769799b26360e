"""End to end on a tiny synthetic scene (CPU): the loss falls, the depth error improves, resume continues
exactly, the exported checkpoint installs and runs in `mvsrecon infer`, NaN stops cleanly."""
from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest
import torch

from mvsrecon.geometry.camera import backproject
from mvsrecon.io.pfm import read_pfm
from mvsrecon.model import build_mvsformer, load_official_state_dict
from mvsrecon.model.weights import import_weights, read_checkpoint
from mvsrecon.stage import read_marker
from mvsrecon.train import TrainingError, TrainOptions, load_config, train
from mvsrecon.train.batch import BatchSource
from mvsrecon.train.checkpoint import load_training_state
from mvsrecon.train.evaluate import evaluate_depth
from mvsrecon.train.loop import build_training_set
from mvsrecon.train.sampler import MultiScaleSampler
from mvsrecon.train.schedule import WarmupCosine

OPTS = TrainOptions(threads=1)


def _train(conf, run, **kwargs):
    """``train(...)`` with the loss and learning rates of every step, as its progress events report them."""
    events = []
    summary = train(conf, run, progress=events.append, **{"options": OPTS, **kwargs})
    assert [e.kind for e in events][0] == "start" and events[-1].info["summary"] is summary
    items = [e for e in events if e.kind == "item"]
    return summary, [e.info["loss"] for e in items], [e.info["lrs"] for e in items]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    out = tmp_path_factory.mktemp("train") / "scene"
    run_synthetic(SyntheticConfig(seed=0, views=5, width=128, height=96), out)
    return out


pytestmark = pytest.mark.usefixtures("one_thread")


def _rows(run):
    with open(run / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_train_resume_export_and_infer(scene, tmp_path):
    conf = load_config("synthetic", {"data.root": str(scene)})  # DINO variant, 64x64, batch 2, 32 steps
    run = tmp_path / "run"
    first, first_losses, first_lrs = _train(conf, run, options=dataclasses.replace(OPTS, stop_at_step=16))
    assert (first.start_step, first.step, first.total_steps) == (0, 16, 32)
    assert load_training_state(run / "checkpoints" / "last.pt")["step"] == 16
    assert read_marker(run)["complete"] is False and read_marker(run)["summary"]["step"] == 16
    second, second_losses, second_lrs = _train(conf, run, resume=True)
    assert (second.start_step, second.step) == (16, 32)
    assert read_marker(run)["complete"] is True and read_marker(run)["summary"]["last_loss"] == second_losses[-1]

    # the schedule continues where it stopped: warm-up 3, cosine to 1% over 32 steps
    lrs = [lr["cnn"] for lr in first_lrs + second_lrs]
    expected = [5e-3 * WarmupCosine(3, 32, 0.01)(k) for k in range(32)]
    assert lrs == pytest.approx(expected, rel=1e-9, abs=1e-12)
    rows = _rows(run)
    assert [int(r["step"]) for r in rows] == list(range(1, 33))

    # the loss falls clearly
    losses = first_losses + second_losses
    assert all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-6:]) < np.mean(losses[:6]) - 1.0, losses

    # the trained model's depth error on the scene beats the initial one
    ds = build_training_set(conf)
    torch.manual_seed(conf.seed)  # the run's initial weights
    model = build_mvsformer(conf.variant)
    before = evaluate_depth(model, ds)
    load_official_state_dict(model, read_checkpoint(second.model))
    after = evaluate_depth(model, ds)
    print("depth error before / after:", {k: (before[k], after[k]) for k in ("mae", "within_rel_0.1")})
    # 32 steps from scratch are chaotic: one-pixel changes in the GT resize moved `after / before` between
    # 0.57 and 0.85 (0.75 on this data); the gain in pixels within 10 % is steadier (+0.16 to +0.18)
    assert after["mae"] < 0.9 * before["mae"], (before, after)
    assert after["within_rel_0.1"] > before["within_rel_0.1"] + 0.05, (before, after)

    # the export is an official-style checkpoint: weights import accepts it and infer runs on it
    raw = torch.load(second.model, weights_only=True)
    assert set(raw) >= {"state_dict", "epoch"} and "encoder.conv00.conv.weight" in raw["state_dict"]
    installed = import_weights(second.model, "mvsformer-p", home=tmp_path / "home")
    from mvsrecon.depth.stage import DepthConfig
    from mvsrecon.pipeline.infer import InferOptions, infer_workspace

    out = infer_workspace(DepthConfig(estimator="mvsformer-p", num_src=2), scene, tmp_path / "infer",
                          options=InferOptions(device="cpu", weights=str(installed))).depth.out
    errors = []
    for gt_file in sorted((scene / "gt" / "depth").glob("*.pfm")):
        pred, gt = read_pfm(out / "depth" / gt_file.name), read_pfm(gt_file)
        valid = (gt > 0) & (pred > 0)
        assert pred.shape == gt.shape and valid.mean() > 0.5
        errors.append(np.abs(pred - gt)[valid].mean())
    print("infer mae per view:", errors, "losses:", losses)
    assert np.mean(errors) < before["mae"], (errors, before)


def _check_exact_resume(conf, tmp_path):
    rng = torch.get_rng_state()
    _, whole, lrs = _train(conf, tmp_path / "whole")
    assert torch.equal(torch.get_rng_state(), rng)  # the caller's global RNG is left as it was
    _, part, _ = _train(conf, tmp_path / "part", options=dataclasses.replace(OPTS, stop_at_step=2))
    rest, rest_losses, _ = _train(conf, tmp_path / "part", resume=True)
    assert rest.start_step == 2 and len(whole) == 4
    assert part + rest_losses == whole  # bit-identical on CPU
    a = torch.load(tmp_path / "whole" / "model.pth", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "part" / "model.pth", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    return whole, lrs


def test_resumed_run_reproduces_the_uninterrupted_losses(scene, tmp_path):
    conf = load_config("synthetic", {"data.root": str(scene), "scales.batch_size": 1,
                                     "scales.sub_batch": {"64": 1}, "max_steps": 4, "checkpoint_every": 4})
    _check_exact_resume(conf, tmp_path)
    kept = sorted(p.name for p in (tmp_path / "part" / "checkpoints").glob("*.pt"))
    assert kept == ["last.pt", "step_0000002.pt", "step_0000004.pt"]  # the stop writes one too


@pytest.mark.slow
def test_twins_variant_trains_resumes_exactly_and_exports(scene, tmp_path):
    """MVSFormer (trainable Twins, stochastic depth): resume restores the RNG, so losses match exactly."""
    conf = load_config("synthetic", {"data.root": str(scene), "variant": "mvsformer", "scales.batch_size": 1,
                                     "scales.sub_batch": {"64": 1}, "max_steps": 4, "checkpoint_every": 4})
    whole, lrs = _check_exact_resume(conf, tmp_path)
    assert all(math.isfinite(x) for x in whole)
    assert lrs[2]["vit"] == pytest.approx(3e-5 * 2 / 3) and lrs[2]["cnn"] == pytest.approx(5e-3 * 2 / 3)
    installed = import_weights(tmp_path / "whole" / "model.pth", "mvsformer", home=tmp_path / "home")
    assert installed.is_file()
    _, longer, _ = _train(dataclasses.replace(conf, max_steps=30, checkpoint_every=30, scales=dataclasses.replace(
        conf.scales, batch_size=2, sub_batch={"64": 2})), tmp_path / "longer")
    assert np.mean(longer[-6:]) < np.mean(longer[:6]) - 0.5, longer


def test_run_folder_rules(scene, tmp_path):
    conf = load_config("synthetic", {"data.root": str(scene), "max_steps": 1, "scales.batch_size": 1,
                                     "scales.sub_batch": {"64": 1}})
    from mvsrecon.errors import InputError, StageConfigError

    with pytest.raises(InputError, match="nothing to resume"):
        train(conf, tmp_path / "run", resume=True, options=OPTS)
    train(conf, tmp_path / "run", options=OPTS)
    with pytest.raises(TrainingError, match="already holds a training run"):
        train(conf, tmp_path / "run", options=OPTS)
    other = dataclasses.replace(conf, optim=dataclasses.replace(conf.optim, lr=1e-4))
    with pytest.raises(StageConfigError, match=r"changed: \S*lr\b") as e:
        train(other, tmp_path / "run", resume=True, options=OPTS)
    assert "--resume" in e.value.fix and "init_weights" in e.value.fix


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(scene, tmp_path, monkeypatch):
    import mvsrecon.train.loop as loop

    conf = load_config("synthetic", {"data.root": str(scene), "max_steps": 6, "checkpoint_every": 2,
                                     "scales.batch_size": 1, "scales.sub_batch": {"64": 1}})
    real = loop.cascade_loss
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        total, parts = real(*args, **kwargs)
        calls["n"] += 1
        return (total * float("nan"), parts) if calls["n"] == 3 else (total, parts)

    monkeypatch.setattr(loop, "cascade_loss", poisoned)
    run = tmp_path / "run"
    with pytest.raises(TrainingError) as e:
        train(conf, run, options=OPTS)
    assert "nan at step 3" in str(e.value) and "diverged" in str(e.value)
    assert e.value.path == run / "checkpoints" / "last.pt" and "last good checkpoint" in e.value.fix
    state = load_training_state(run / "checkpoints" / "last.pt")
    assert state["step"] == 2 and all(torch.isfinite(v).all() for v in state["model"].values()
                                      if v.is_floating_point())
    assert torch.load(run / "model.pth", weights_only=True)["step"] == 2
    assert [r["step"] for r in _rows(run)] == ["1", "2", "3"] and _rows(run)[-1]["loss"] == "nan"


def test_batches_are_a_pure_function_of_the_step(scene):
    conf = load_config("synthetic", {"data.root": str(scene)})
    ds = build_training_set(conf)
    source = BatchSource(ds, MultiScaleSampler(len(ds), conf.scales, conf.seed), conf.data, conf.augment, conf.seed)
    plan_a, a = source[7]
    plan_b, b = source[7]
    _, c = source[8]
    assert plan_a == plan_b and all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["imgs"], c["imgs"])
    assert a["imgs"].shape == (2, 3, 3, 64, 64) and a["depth"].shape == (2, 64, 64)
    from mvsrecon.train.loop import _batches

    loaded = list(_batches(source, 7, 9, workers=1))  # worker processes give the same batches
    assert [p for p, _ in loaded] == [plan_a, source.sampler.plan(8)]
    assert torch.equal(loaded[0][1]["imgs"], a["imgs"]) and torch.equal(loaded[1][1]["depth"], c["depth"])


def test_sample_geometry_matches_the_ground_truth(scene):
    """Back-project the cropped, resized reference depth with the sample's K and T, re-project into the
    original view: the original GT depth agrees (the crop's K is consistent with its pixels)."""
    conf = load_config("synthetic", {"data.root": str(scene), "augment.enabled": False,
                                     "data.resize_range": [0.8, 1.0], "data.min_resize": 0.5,
                                     "scales.sizes": [[64, 64]]})
    ds = build_training_set(conf)
    source = BatchSource(ds, MultiScaleSampler(len(ds), conf.scales, conf.seed), conf.data, conf.augment, conf.seed)
    checked = 0
    for step in range(3):
        plan, batch = source[step]
        for j, idx in enumerate(plan.samples):
            ref = ds.samples[idx]
            full = ds.read_view(ref, ref.ref, with_depth=True)
            K, T = batch["proj"][j, 0, 1, :3, :3].double(), batch["proj"][j, 0, 0].double()
            depth, mask = batch["depth"][j].double(), batch["mask"][j]
            v, u = torch.nonzero(mask, as_tuple=True)
            z = depth[v, u].numpy()
            world = backproject(u.double(), v.double(), depth[v, u], K, T).numpy()  # N,3
            x = full.K @ (world @ full.T[:3, :3].T + full.T[:3, 3]).T
            u0, v0, z0 = x[0] / x[2], x[1] / x[2], x[2]
            ui, vi = np.round(u0).astype(int), np.round(v0).astype(int)
            inside = (ui >= 0) & (vi >= 0) & (ui < full.depth.shape[1]) & (vi < full.depth.shape[0])
            agree = np.abs(full.depth[vi[inside], ui[inside]] - z0[inside]) < 0.02 * z0[inside]
            assert inside.mean() > 0.99 and agree.mean() > 0.9, (agree.mean(), plan.size)
            assert np.allclose(z0, z, rtol=1e-6)  # same camera: z is preserved
            checked += 1
    assert checked == 6
