"""Checkpoint verification, import, list, download (file://) and strict loading."""
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mvsrecon.errors import WeightsError
from mvsrecon.model import get_variant
from mvsrecon.model.weights import (download_weights, import_weights, installed_weights, list_weights,
                                    load_mvsformer, read_checkpoint)

from conftest import SHARED_DIR

PARITY = SHARED_DIR / "parity"
needs_parity = pytest.mark.skipif(not (PARITY / "make_weights.py").is_file(), reason="parity data not found")


def _make_weights():
    spec = importlib.util.spec_from_file_location("make_weights", PARITY / "make_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def dino_sd():
    if not (PARITY / "make_weights.py").is_file():
        pytest.skip("parity data not found")
    return _make_weights().make_state_dict(str(PARITY / "mvsformer_dino_manifest.json"), seed=3)


@pytest.fixture
def official_ckpt(tmp_path, dino_sd):
    """A file laid out like the official best.pth: DDP 'module.' prefix under 'state_dict'."""
    path = tmp_path / "best.pth"
    torch.save({"epoch": 9, "state_dict": {f"module.{k}": v for k, v in dino_sd.items()}}, path)
    return path


@needs_parity
@pytest.mark.parametrize("variant,official", [("mvsformer", "twins"), ("mvsformer-p", "dino")])
def test_manifest_matches_the_released_checkpoints(variant, official):
    ref = json.loads((PARITY / f"mvsformer_{official}_manifest.json").read_text())["tensors"]
    ours = get_variant(official).manifest()
    assert sorted(ours) == sorted(t["key"] for t in ref)  # the same keys
    assert all(list(ours[t["key"]][0]) == t["shape"] for t in ref)


def test_import_list_and_load(tmp_path, official_ckpt, dino_sd):
    home = tmp_path / "home"
    path = import_weights(official_ckpt, "mvsformer-p", home=home)
    assert path == installed_weights("dino", home)
    rows = {r["variant"]: r for r in list_weights(home)}
    assert rows["mvsformer-p"]["installed"] and not rows["mvsformer"]["installed"]
    assert len(rows["mvsformer-p"]["sha256"]) == 64
    model = load_mvsformer("mvsformer-p", home=home)
    from mvsrecon.model import ours_to_official

    loaded = ours_to_official(model.state_dict(), "mvsformer-p")
    assert all(torch.equal(loaded[k], v) for k, v in dino_sd.items())


def test_renamed_key_and_wrong_shape_are_named(tmp_path, dino_sd):
    sd = dict(dino_sd)
    key = "encoder.conv00.conv.weight"
    sd["encoder.conv00.conv.weights"] = sd.pop(key)
    torch.save(sd, tmp_path / "renamed.pth")
    with pytest.raises(WeightsError) as e:
        import_weights(tmp_path / "renamed.pth", "mvsformer-p", home=tmp_path)
    assert key in str(e.value) and "encoder.conv00.conv.weights" in str(e.value)
    sd = dict(dino_sd)
    sd[key] = torch.zeros(8, 3, 5, 5)
    torch.save(sd, tmp_path / "shape.pth")
    with pytest.raises(WeightsError, match=r"wrong shape: encoder\.conv00\.conv\.weight"):
        import_weights(tmp_path / "shape.pth", "mvsformer-p", home=tmp_path)
    with pytest.raises(WeightsError, match="does not match the mvsformer network"):
        import_weights(tmp_path / "shape.pth", "mvsformer", home=tmp_path)


class Evil:
    """An arbitrary object: loading it would need full unpickling."""


def test_untrusted_pickle_and_garbage_are_refused(tmp_path):
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="cannot read checkpoint"):
        read_checkpoint(tmp_path / "junk.pth")

    torch.save({"state_dict": Evil()}, tmp_path / "evil.pth")
    with pytest.raises(WeightsError, match=r"holds Python objects \(.*Evil\).*refused") as e:
        read_checkpoint(tmp_path / "evil.pth")
    assert "weights_only" not in str(e.value) and e.value.path == tmp_path / "evil.pth"

    import zipfile  # inside a release zip: the error names the zip, not the file extracted from it

    with zipfile.ZipFile(tmp_path / "evil.zip", "w") as zf:
        zf.write(tmp_path / "evil.pth", "MVSFormer/best.pth")
    with pytest.raises(WeightsError, match="refused") as e:
        read_checkpoint(tmp_path / "evil.zip")
    assert "weights_only" not in str(e.value) and e.value.path == tmp_path / "evil.zip"


def test_release_zip_and_file_url_download(tmp_path, official_ckpt):
    import zipfile

    zpath = tmp_path / "MVSFormer-P.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        zf.write(official_ckpt, "MVSFormer-P/best.pth")
        zf.writestr("MVSFormer-P/config.json", "{}")
    seen = []
    path = download_weights("mvsformer-p", zpath.as_uri(), home=tmp_path / "h",
                            progress=lambda done, total: seen.append(done))
    assert path.is_file() and seen and seen[-1] == zpath.stat().st_size
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["source"] == zpath.as_uri()
    with pytest.raises(WeightsError, match="download failed"):
        download_weights("mvsformer-p", (tmp_path / "missing.pth").as_uri(), home=tmp_path / "h")
    with pytest.raises(WeightsError, match="no direct download URL"):
        download_weights("mvsformer", None, home=tmp_path / "h")


def test_cli_import_and_list(tmp_path, official_ckpt):
    env = {"MVSRECON_HOME": str(tmp_path / "home"), "PATH": "/usr/bin:/bin"}
    import os

    env = {**os.environ, **env}
    r = subprocess.run([sys.executable, "-m", "cli.main", "weights", "import", str(official_ckpt),
                        "--variant", "mvsformer"], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "does not match" in r.stderr
    r = subprocess.run([sys.executable, "-m", "cli.main", "weights", "import", str(official_ckpt),
                        "--variant", "mvsformer-p"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "cli.main", "weights", "list"], capture_output=True, text=True,
                       env={**env, "COLUMNS": "200"})
    assert r.returncode == 0 and "mvsformer-p" in r.stdout and "yes" in r.stdout


class RunsCode:
    """A pickle that runs a shell command when fully unpickled."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("how", ["raw pickle", "raw pickle protocol 0", "torch.save"])
def test_a_checkpoint_that_would_run_code_is_named_unsafe_not_damaged(tmp_path, how):
    """Refused as before, but named for what it is, without torch's pickle-protocol UserWarning."""
    import pickle
    import warnings

    marker, ckpt = tmp_path / "ran", tmp_path / "evil.pth"
    obj = {"state_dict": RunsCode(marker)}
    if how == "torch.save":
        torch.save(obj, ckpt)
    else:
        ckpt.write_bytes(pickle.dumps(obj, protocol=0 if how.endswith("0") else 4))
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        with pytest.raises(WeightsError) as e:
            read_checkpoint(ckpt)
    assert "holds Python objects (posix.system" in e.value.message or "(os.system" in e.value.message, e.value
    assert "can run code from it, so it is refused (nothing in it was run)" in e.value.message
    assert "damaged" not in e.value.message and not said, [str(w.message) for w in said]
    assert not marker.exists()
