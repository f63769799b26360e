"""Range checks of the numbers a user types, and the limits the machine sets (its CPUs).

Every ``validate()`` checks its numeric options with :func:`check_int` and :func:`check_float`,
so a value outside its range is an :class:`~mvsrecon.errors.InputError` naming the flag before
any work starts, never a native crash, an allocation the machine cannot make, or an exception
deep inside a library (a negative seed in pycolmap, a 2**40 width in numpy).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from ..errors import InputError

INT32_MAX = 2**31 - 1
"""The largest value a C++ ``int`` (pycolmap's options, its seed) can hold."""
SEED_MAX = INT32_MAX
"""Seeds are non-negative and fit pycolmap's and numpy's seeds."""
MAX_SOURCES = 1000
"""Most ranked source views an option may ask for (views keep their full ranked list anyway)."""


def available_cpus() -> int:
    """The CPUs this process may use: its affinity mask, and a cgroup (container) CPU quota
    when there is one, rounded up; at least 1."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            cpus = min(cpus, math.ceil(int(quota) / int(period)))
    except (OSError, ValueError):
        pass
    return max(1, cpus)


def check_int(flag: str, value: int | None, low: int, high: int, fix: str | None = None) -> None:
    """InputError naming ``flag`` unless ``low <= value <= high`` (None: not given, fine)."""
    if value is None:
        return
    if not low <= value <= high:
        span = f"at least {low}" if high >= INT32_MAX else f"in {low} .. {high}"
        raise InputError(f"{flag} must be {span}, got {value}", fix=fix)


def check_float(flag: str, value: float | None, low: float, high: float, *, low_open: bool = False,
                high_open: bool = False, fix: str | None = None) -> None:
    """InputError naming ``flag`` unless ``value`` is a finite number in the interval from ``low``
    to ``high`` (open at an end where asked; None: not given, fine)."""
    if value is None:
        return
    above = value > low if low_open else value >= low
    below = value < high if high_open else value <= high
    if not (math.isfinite(value) and above and below):
        span = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise InputError(f"{flag} must be in {span}, got {value:g}", fix=fix)


def check_threads(threads: int | None, flag: str = "--threads", limit: int | None = None) -> None:
    """InputError naming ``flag`` for a thread count below 1 or above ``limit`` (default: the
    CPUs of this machine, :func:`available_cpus`); None means all of them. More threads than CPUs
    buy nothing and cost memory: every native worker thread allocates its own buffers (10**9
    of them grew one SfM child to 23.6 GB before the kernel killed it)."""
    if threads is None:
        return
    cpus = available_cpus() if limit is None else limit
    if not 1 <= threads <= cpus:
        has = f"this machine has {cpus} CPU{'s' if cpus > 1 else ''}" if limit is None else f"at most {cpus}"
        raise InputError(f"{flag} must be in 1 .. {cpus} ({has}), got {threads}",
                         fix="leave --threads out to use all cores")
