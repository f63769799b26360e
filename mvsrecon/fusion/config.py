"""The fusion options (torch-free, so the command line can build its options from them)."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError
from ..stage import option_name
from ..utils.limits import MAX_SOURCES, check_float, check_int

METHODS = ("dynamic", "static")
MAX_THRESHOLD = 1e12
"""Largest value of a threshold or size option (beyond it float32 arithmetic loses the point)."""


@dataclass
class FusionConfig:
    """Options of the fusion stage (every field is hashed into stage.json)."""

    method: str = "dynamic"
    """Consistency check: 'dynamic' (Yan et al. 2020, MVSFormer's Tanks-and-Temples setting) or
    'static' (fixed thresholds, MVSFormer's DTU setting)."""
    conf: float = 0.5
    """Minimum confidence of a reference pixel (static also drops source pixels below it)."""
    num_src: int = 10
    """Best-ranked source views used per view (1 .. 1000): depth compares each view with them, fusion
    checks its pixels against them, scene preparation lists them and lends their sparse points to a
    view observing fewer than --min-points."""
    pix_base: float = 4.0
    """dynamic: a source agrees at level n when its reprojection error is below n / --pix-base px."""
    depth_base: float = 1300.0
    """dynamic: ... and its relative depth difference is below n / --depth-base."""
    max_reproj: float = 1.0
    """static: largest reprojection error (pixels) of an agreeing source."""
    max_depth_diff: float = 0.01
    """static: largest relative depth difference of an agreeing source."""
    min_views: int = 1
    """Agreeing sources a pixel needs (the reference not counted). dynamic: the smallest n of its
    "n sources agree at level n" (1: also surface seen by the reference and one source, whose round
    trip is within level 1; 2: Yan et al.); static: sources within its thresholds (DTU setting: 2)."""
    voxel: float | None = None
    """Merge the points inside each voxel of this size (world units); leave it out for no merging."""
    max_spread: float = 0.05
    """Relative spread of inverse depth within which the four source pixels around a read position
    count as one surface (read bilinearly); beyond it only those that agree with the nearest pixel
    are read (depth edges, outliers)."""
    mark_fused: bool = True
    """Mark the source pixels that a point was fused from, so they are not emitted again."""
    mark_radius: float = 1.0
    """Which source pixels a point consumes: the nearest to where each agreeing source's depth
    was read and every pixel less than this (px, along both axes) from there. 1: the pixels the
    depth was interpolated from (a surface sample is emitted about once); 0.5: the nearest only
    (a denser cloud where views see the surface at different scales)."""
    average: bool = True
    """Place a point at the mean of the reference's and the agreeing sources' 3D points (--no-average:
    at the reference pixel's own point; colour, normal and confidence are averaged either way)."""

    def validate(self) -> None:
        """Raise InputError, naming the flag, for values no run can use."""
        if self.method not in METHODS:
            raise InputError(f"unknown --method '{self.method}'", fix=f"use one of: {', '.join(METHODS)}")
        check_float("--conf", self.conf, 0, 1, fix="confidences are in [0, 1]; try 0.5")
        check_int("--num-src", self.num_src, 1, MAX_SOURCES)
        for name in ("pix_base", "depth_base", "max_reproj", "max_depth_diff"):
            check_float(option_name(name), getattr(self, name), 0, MAX_THRESHOLD, low_open=True,
                        fix="it is a consistency threshold; see --help for the default")
        # a pixel is checked against --num-src sources, so it can never have more agreeing ones
        check_int("--min-views", self.min_views, 1, self.num_src,
                  fix=f"agreeing sources are counted among the --num-src {self.num_src} checked; "
                      "1 or 2 is usual")
        check_float("--max-spread", self.max_spread, 0, MAX_THRESHOLD, fix="the default is 0.05")
        check_float("--mark-radius", self.mark_radius, 0, 2, low_open=True,
                    fix="1 marks the pixels a depth was read from; 0.5 the nearest only")
        check_float("--voxel", self.voxel, 0, MAX_THRESHOLD, low_open=True,
                    fix="a size in world units, such as 0.005; leave --voxel out for no merging")
