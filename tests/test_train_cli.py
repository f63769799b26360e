"""`mvsrecon train`: preset + key=value options, --stop-at-step, --resume with the run's own config, errors."""
from __future__ import annotations

import json

import pytest
import torch

from cli.cmd_train import split_specs
from mvsrecon.errors import InputError


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    out = tmp_path_factory.mktemp("cli") / "scene"
    run_synthetic(SyntheticConfig(seed=1, views=4, width=128, height=96), out)
    return out


def test_split_specs():
    assert split_specs(["synthetic", "optim.lr=1e-4", "max_steps=3"]) == ("synthetic", ["optim.lr=1e-4",
                                                                                       "max_steps=3"])
    assert split_specs(["a=1"]) == (None, ["a=1"])
    with pytest.raises(InputError, match="more than one config"):
        split_specs(["synthetic", "dtu-mvsformer"])


def test_train_command_runs_stops_and_resumes(scene, tmp_path, capsys):
    from cli.main import main

    run = tmp_path / "run"
    old = torch.get_num_threads()
    try:
        main(["train", "synthetic", "max_steps=2", "checkpoint_every=2", "scales.batch_size=1",
              'scales.sub_batch={"64": 1}', "--data", str(scene), "--out", str(run), "--device", "cpu",
              "--threads", "1", "--stop-at-step", "1", "--no-progress"])
        out = capsys.readouterr().out
        assert "0 → 1 of 2" in out and "resume with" in out and "mvsrecon weights import" in out
        saved = json.loads((run / "stage.json").read_text())
        assert saved["config"]["data"]["root"] == str(scene) and saved["summary"]["total_steps"] == 2
        main(["train", "--out", str(run), "--resume", "--threads", "1", "--no-progress"])
        out = capsys.readouterr().out
        assert "1 → 2 of 2" in out and "resume with" not in out
        assert torch.load(run / "model.pth", weights_only=True)["step"] == 2
        with pytest.raises(SystemExit) as e:  # a second run into the same folder
            main(["train", "synthetic", "--data", str(scene), "--out", str(run), "--no-progress"])
        assert e.value.code == 2
        assert "already holds a training run" in capsys.readouterr().err
    finally:
        torch.set_num_threads(old)
