"""The options of the pipeline commands: :class:`RunConfig` (every stage's config) and
:class:`InferOptions`, how the depth and fusion stages run (device, threads, sharding), which
does not change their outputs and so is not hashed. Torch-free, so the command line can build
and check its options without loading torch."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from ..depth.config import DepthConfig
from ..errors import InputError
from ..fusion.config import FusionConfig
from ..scene.prepare import PrepareConfig
from ..sfm.config import SfMConfig
from ..utils import limits
from ..utils.ray_cluster import EXECUTORS, check_executor  # noqa: F401 - EXECUTORS: the --executor choices (help)

PRECISIONS = ("auto", "fp32", "bf16", "fp16")
DEVICE_FIX = "use auto, cpu, cuda or cuda:N"
DEVICES = ("auto", "cpu", "cuda", "cuda:N")
"""The forms ``--device`` takes (N: a GPU's index)."""
RAY_MAX_THREADS = 1024
"""Most CPUs one Ray worker may ask for (the cluster's nodes, not this machine, bound it)."""


@dataclass
class RunConfig:
    """The options of every stage of a run."""

    sfm: SfMConfig = field(default_factory=SfMConfig)
    prepare: PrepareConfig = field(default_factory=PrepareConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)


@dataclass
class InferOptions:
    """Run options of the depth stage that do not change its outputs (not hashed)."""

    device: str = "auto"
    """auto (cuda when there is one, else cpu), cpu, cuda or cuda:N."""
    threads: int | None = None
    """CPU threads, at most the CPUs this machine has (default: all of them)."""
    shard: str | None = None
    """i/n: process every n-th view starting at i, 0 <= i < n (n jobs sharing one output folder)."""
    weights: str | None = None
    """An MVSFormer checkpoint to use instead of the installed weights."""
    precision: str = "auto"
    """MVSFormer's arithmetic: auto (fp32 on the CPU, fp16 on CUDA), fp32, bf16 or fp16 (autocast;
    depth error against fp32 in bench/README.md)."""
    executor: str = "local"
    """local or ray: where the work runs (ray: on the workers of a Ray cluster; SfM sends them its
    feature extraction and matching, one CPU per photo or pair batch, the depth stage its views, each
    on --threads CPUs (default 1) or one GPU with --device cuda)."""
    ray_address: str | None = None
    """HEAD:PORT of the Ray cluster for --executor ray (default: join the local one or start one, as
    ray.init() does)."""

    def validate(self) -> None:
        """Raise InputError, naming the flag, for values no run can use; ``--device`` is checked
        against the GPUs torch sees."""
        check_device(self.device)
        # a Ray worker's CPUs are another machine's: the executor checks them against the cluster
        check_threads(self.threads, limit=RAY_MAX_THREADS if self.executor == "ray" else None)
        parse_shard(self.shard)
        if self.weights is not None:
            path = Path(self.weights)
            if not path.is_file():
                raise InputError(f"--weights: {'a folder, not a file' if path.is_dir() else 'file not found'}",
                                 path, "pass an MVSFormer checkpoint (best.pth or its release .zip)")
        if self.precision.lower() not in PRECISIONS:
            raise InputError(f"unknown --precision {self.precision!r}", fix=f"use one of: {', '.join(PRECISIONS)}")
        check_executor(self.executor, self.ray_address)


def check_device(name: str | None) -> None:
    """InputError naming --device for a name other than auto, cpu, cuda, cuda:N, or a GPU torch
    does not see (torch is loaded for a cuda name only)."""
    if name is None or str(name) in ("auto", "cpu"):
        return
    if not re.fullmatch(r"cuda(:\d+)?", str(name)):
        raise InputError(f"unknown --device {name!r}", fix=DEVICE_FIX)
    from ..utils.device import resolve_device

    resolve_device(name)


def check_threads(threads: int | None, limit: int | None = None) -> None:
    """InputError naming --threads for a count below 1 or above ``limit`` (default: the CPUs of
    this machine; None: all cores)."""
    limits.check_threads(threads, limit=limit)


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"i/n"`` -> (i, n) with 0 <= i < n, or an InputError naming --shard."""
    if not text:
        return None
    fix = "use --shard i/n with 0 <= i < n, e.g. --shard 0/4 ... --shard 3/4 for four jobs"
    try:
        i, n = (int(t) for t in text.split("/"))
    except ValueError:
        raise InputError(f"--shard must look like i/n (e.g. 0/4), got '{text}'", fix=fix) from None
    if n < 1 or not 0 <= i < n:
        raise InputError(f"--shard {text}: the job index i must be in 0 .. n-1", fix=fix)
    return i, n
