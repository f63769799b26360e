"""How the depth and fusion stages run (device, threads, sharding): options that do not change
their outputs, so they are not hashed. Torch-free, so the command line can build its options from them."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError


@dataclass
class InferOptions:
    """Run options of the depth stage that do not change its outputs (not hashed)."""

    device: str = "auto"
    """auto (cuda when there is one, else cpu), cpu, cuda or cuda:N."""
    threads: int | None = None
    """CPU threads (default: all cores)."""
    shard: str | None = None
    """i/n: process every n-th view starting at i (n jobs sharing one output folder)."""
    weights: str | None = None
    """An MVSFormer checkpoint to use instead of the installed weights."""
    precision: str = "auto"
    """MVSFormer's arithmetic: auto (fp32 on the CPU, fp16 on CUDA), fp32, bf16 or fp16 (autocast;
    depth error against fp32 in bench/README.md)."""


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"i/n"`` -> (i, n), or an InputError naming --shard."""
    if not text:
        return None
    try:
        i, n = (int(t) for t in text.split("/"))
    except ValueError:
        raise InputError(f"--shard must look like i/n (e.g. 0/4), got '{text}'") from None
    return i, n
