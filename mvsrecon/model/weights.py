"""MVSFormer checkpoints: verification, import, download and loading.

Official checkpoints (``best.pth`` in the release zips) hold ``{'state_dict': ..., ...}`` saved
from a DistributedDataParallel wrapper, so keys carry a ``module.`` prefix. We accept a plain
state dict or one nested under ``state_dict``/``model``, strip the prefix, and verify the keys,
shapes and dtypes against the variant's manifest (``Variant.manifest``), which is derived from our
own network through the official key table, so it is exactly what ``load_state_dict`` with
``strict=True`` needs.

Installed weights live in ``$MVSRECON_HOME/weights`` (default ``~/.cache/mvsrecon/weights``) as
``<variant>.pth`` (official key names, float32, no prefix) and ``<variant>.json`` (sha256 of the
original file, its source, the import time). Checkpoints are untrusted input and are always read
with ``torch.load(..., weights_only=True)``.
"""
from __future__ import annotations

import json
import os
import pickle
import re
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping

import torch

from ..errors import WeightsError
from ..io.atomic import atomic_path, write_json_atomic
from ..utils.files import sha256_file
from .keymap import strip_ddp_prefix, verify_state_dict
from .variants import VARIANTS, get_variant


def mvsrecon_home() -> Path:
    """``$MVSRECON_HOME``, default ``~/.cache/mvsrecon``."""
    return Path(os.environ.get("MVSRECON_HOME", Path.home() / ".cache" / "mvsrecon")).expanduser()


def weights_dir(home: str | Path | None = None) -> Path:
    return (Path(home) if home else mvsrecon_home()) / "weights"


# ----------------------------------------------------------------------------- reading


_UNSAFE_GLOBAL = re.compile(r"(?:Unsupported global: GLOBAL|unsupported GLOBAL) ([\w.]+)")
_SAFE_MODULES = ("torch", "collections", "numpy", "builtins", "_codecs")
"""Modules whose names a checkpoint's pickle may hold (what ``weights_only`` loading accepts)."""


def pickle_globals(path: str | Path) -> list[str]:
    """The ``module.name`` of every global a pickle file (or the ``data.pkl`` of a torch zip
    checkpoint) refers to, read with ``pickletools`` (which decodes, never runs, the pickle); []
    for a file that is no pickle."""
    import io
    import pickletools

    try:
        data = Path(path).read_bytes()
        if zipfile.is_zipfile(io.BytesIO(data)):
            with zipfile.ZipFile(io.BytesIO(data)) as zf:
                name = next((n for n in zf.namelist() if n.endswith("data.pkl")), None)
                data = zf.read(name) if name else b""
        found, strings = [], []
        for op, arg, _ in pickletools.genops(io.BytesIO(data)):
            if op.name == "GLOBAL":
                found.append(str(arg).replace(" ", "."))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                found.append(f"{strings[-2]}.{strings[-1]}")
            elif isinstance(arg, str):
                strings.append(arg)
        return found
    except Exception:  # noqa: BLE001 - not a pickle, or a damaged one: no globals to name
        return []


def _unsafe_globals(path: str | Path) -> list[str]:
    return sorted({g for g in pickle_globals(path) if g.split(".")[0] not in _SAFE_MODULES})
_READ_FIX = "pass an official MVSFormer best.pth (or its release .zip), or a model.pth from `mvsrecon train`"


def describe_load_error(e: Exception, path: str | Path | None = None) -> str:
    """Why ``torch.load(..., weights_only=True)`` of ``path`` failed, in words for the user.

    torch's own message advises loading the file with ``weights_only=False``, which runs any code
    the file holds; checkpoints are untrusted input, so that text is never passed on. A pickle
    that names functions or classes outside torch's (``os.system``, a class of its own) is said
    to be unsafe, not damaged.
    """
    text = str(e)
    found = _UNSAFE_GLOBAL.search(text)
    unsafe = [found.group(1)] if found else (_unsafe_globals(path) if path is not None else [])
    if unsafe:
        return (f"the checkpoint holds Python objects ({', '.join(unsafe[:3])}), not only tensors and plain "
                "containers; loading such a file can run code from it, so it is refused (nothing in it was run)")
    if isinstance(e, pickle.UnpicklingError) or "weights_only" in text:
        return "the file is not a PyTorch checkpoint, or it is damaged"
    first = text.strip().splitlines()[0][:200] if text.strip() else ""
    return f"the file is not a PyTorch checkpoint, or it is damaged ({type(e).__name__}: {first})"


def _torch_load(path: Path, shown: Path) -> Any:
    """``torch.load`` of ``path`` (tensors and plain containers only); errors name ``shown``, the
    file the user gave (``path`` may be a temporary file extracted from it)."""
    import warnings

    try:
        with warnings.catch_warnings():  # torch's advice about raw pickles of other protocols
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as e:
        raise WeightsError("checkpoint file not found", shown, "check the path") from e
    except Exception as e:  # noqa: BLE001 - pickle/zip errors of every kind mean "not a checkpoint"
        raise WeightsError(f"cannot read checkpoint: {describe_load_error(e, path)}", shown, _READ_FIX) from e


def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """The state dict inside ``path`` (a .pth, or a release .zip holding one), prefix stripped."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError("checkpoint file not found", path, "check the path")
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            is_torch_zip = any(n.endswith("data.pkl") for n in names)
            if not is_torch_zip:
                members = sorted((n for n in names if n.endswith(".pth")), key=lambda n: ("best" not in n, n))
                if not members:
                    raise WeightsError("zip archive holds no .pth checkpoint", path,
                                       "pass the official release zip or the best.pth inside it")
                with tempfile.TemporaryDirectory() as tmp:
                    target = Path(zf.extract(members[0], tmp))
                    return extract_state_dict(_torch_load(target, path), path)
    return extract_state_dict(_torch_load(path, path), path)


def extract_state_dict(obj: Any, path: str | Path | None = None) -> dict[str, torch.Tensor]:
    """Unwrap ``{'state_dict': ...}`` / ``{'model': ...}`` nesting and strip ``module.`` prefixes."""
    for _ in range(3):
        if isinstance(obj, Mapping) and not _is_tensor_dict(obj):
            for key in ("state_dict", "model", "model_state_dict", "module"):
                if key in obj and isinstance(obj[key], Mapping):
                    obj = obj[key]
                    break
            else:
                break
    if not isinstance(obj, Mapping) or not _is_tensor_dict(obj):
        raise WeightsError("checkpoint holds no state dict of tensors", path,
                           "pass an MVSFormer checkpoint (a dict of tensors, possibly under 'state_dict')")
    return strip_ddp_prefix(obj)


def _is_tensor_dict(obj: Mapping) -> bool:
    return len(obj) > 0 and all(isinstance(v, torch.Tensor) for v in obj.values())


# ----------------------------------------------------------------------------- verification


# ----------------------------------------------------------------------------- install


def import_weights(file: str | Path, variant: str, *, home: str | Path | None = None,
                   source: str | None = None) -> Path:
    """Verify ``file`` against ``variant``'s manifest and install it; returns the installed path."""
    info = get_variant(variant)
    variant, file = info.name, Path(file)
    sd = read_checkpoint(file)
    verify_state_dict(sd, variant, file)
    digest = sha256_file(file)
    if info.sha256 and source and source == info.url and digest != info.sha256:
        raise WeightsError(f"downloaded file has sha256 {digest}, expected {info.sha256}", file,
                           "the download is corrupt or the release changed; retry, or import a file you trust")
    sd = {k: (v.float() if v.is_floating_point() else v).contiguous() for k, v in sd.items()}
    target = weights_dir(home) / f"{variant}.pth"
    with atomic_path(target) as tmp:
        torch.save(sd, tmp)
    write_json_atomic(target.with_suffix(".json"), {
        "variant": variant, "official_class": info.official_class, "sha256": digest,
        "installed_sha256": sha256_file(target), "source": source or str(file.resolve()),
        "tensors": len(sd), "elements": int(sum(v.numel() for v in sd.values())),
        "imported_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    })
    return target


def installed_weights(variant: str, home: str | Path | None = None) -> Path | None:
    """Path of the installed weights of ``variant``, or None."""
    path = weights_dir(home) / f"{get_variant(variant).name}.pth"
    return path if path.is_file() and path.with_suffix(".json").is_file() else None


def list_weights(home: str | Path | None = None) -> list[dict[str, Any]]:
    """One dict per variant: installed or not, with the recorded metadata."""
    rows = []
    for variant, info in VARIANTS.items():
        path = installed_weights(variant, home)
        meta: dict[str, Any] = {}
        if path:
            try:
                meta = json.loads(path.with_suffix(".json").read_text())
            except (OSError, ValueError):
                meta = {}
        rows.append({"variant": variant, "description": info.description, "installed": path is not None,
                     "path": str(path) if path else None, **meta})
    return rows


def download_weights(variant: str, url: str | None = None, *, home: str | Path | None = None,
                     progress: Callable[[int, int | None], None] | None = None, timeout: float = 60.0) -> Path:
    """Download ``url`` (default: the table's URL), verify it and install it; returns the path.

    ``progress(bytes_done, bytes_total_or_None)`` is called as data arrives. ``file://`` URLs work
    too (used by the tests; handy for a checkpoint on a shared disk).
    """
    info = get_variant(variant)
    variant, url = info.name, url or info.url
    if not url:
        raise WeightsError(
            f"no direct download URL is known for {variant}", None,
            f"download it by hand from the {info.release}, then run "
            f"`mvsrecon weights import FILE --variant {variant}` (or pass --url)")
    with tempfile.TemporaryDirectory() as tmp:
        name = Path(urllib.request.url2pathname(urllib.parse.urlparse(url).path)).name or "weights.pth"
        target = Path(tmp) / name
        try:
            with urllib.request.urlopen(url, timeout=timeout) as resp, open(target, "wb") as f:
                length = resp.headers.get("Content-Length")
                total = int(length) if length and length.isdigit() else None
                done = 0
                for chunk in iter(lambda: resp.read(1 << 20), b""):
                    f.write(chunk)
                    done += len(chunk)
                    if progress:
                        progress(done, total)
        except (urllib.error.URLError, OSError, ValueError) as e:
            raise WeightsError(f"download failed: {e}", None,
                               f"check the network and the URL ({url}), or import a local file with "
                               "`mvsrecon weights import`") from e
        return import_weights(target, variant, home=home, source=url)


def load_mvsformer(variant: str, *, path: str | Path | None = None, home: str | Path | None = None,
                   device: str | torch.device = "cpu") -> torch.nn.Module:
    """Build ``variant`` and load its weights (installed ones unless ``path``), strict, eval mode."""
    from . import build_mvsformer, load_official_state_dict

    info = get_variant(variant)
    variant = info.name
    if path is None:
        path = installed_weights(variant, home)
        if path is None:
            raise WeightsError(f"no {variant} weights are installed", weights_dir(home),
                               f"run `mvsrecon weights import FILE --variant {variant}` "
                               f"(file from the {info.release}), or use --estimator planesweep")
    return load_official_state_dict(build_mvsformer(variant), read_checkpoint(path), path).to(device).eval()

