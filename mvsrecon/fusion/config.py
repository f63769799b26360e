"""The fusion options (torch-free, so the command line can build its options from them)."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError
from ..stage import option_name

METHODS = ("dynamic", "static")


@dataclass
class FusionConfig:
    """Options of the fusion stage (every field is hashed into stage.json)."""

    method: str = "dynamic"
    """Consistency check: 'dynamic' (Yan et al. 2020, MVSFormer's Tanks-and-Temples setting) or
    'static' (fixed thresholds, MVSFormer's DTU setting)."""
    conf: float = 0.5
    """Minimum confidence of a reference pixel (static also drops source pixels below it)."""
    num_src: int = 10
    """Number of ranked source views each reference is checked against."""
    pix_base: float = 4.0
    """dynamic: a source agrees at level n when its reprojection error is below n / pix_base px."""
    depth_base: float = 1300.0
    """dynamic: ... and its relative depth difference is below n / depth_base."""
    max_reproj: float = 1.0
    """static: largest reprojection error (pixels) of an agreeing source."""
    max_depth_diff: float = 0.01
    """static: largest relative depth difference of an agreeing source."""
    min_views: int = 1
    """Agreeing sources a pixel needs (the reference not counted). dynamic: the smallest n of its
    "n sources agree at level n" (1: also surface seen by the reference and one source, whose round
    trip is within level 1; 2: Yan et al.); static: sources within its thresholds (DTU setting: 2)."""
    voxel: float | None = None
    """Merge the points inside each voxel of this size (world units); None = no merging."""
    max_spread: float = 0.05
    """Relative spread of inverse depth within which the four source pixels around a read position
    count as one surface (read bilinearly); beyond it only those that agree with the nearest pixel
    are read (depth edges, outliers; see ``geometry.consistency.sample_depth``)."""
    mark_fused: bool = True
    """Mark the source pixels that a point was fused from, so they are not emitted again."""
    mark_radius: float = 1.0
    """Which source pixels a point consumes: the nearest to where each agreeing source's depth
    was read and every pixel less than this (px, along both axes) from there. 1: the pixels the
    depth was interpolated from (a surface sample is emitted about once); 0.5: the nearest only
    (a denser cloud where views see the surface at different scales)."""
    average: bool = True
    """Place a point at the mean of the reference's and the agreeing sources' 3D points (False:
    at the reference pixel's own point; colour, normal and confidence are averaged either way)."""

    def validate(self) -> None:
        """Raise InputError, naming the flag, for values no run can use."""
        if self.method not in METHODS:
            raise InputError(f"unknown --method '{self.method}'", fix=f"use one of: {', '.join(METHODS)}")
        if not 0.0 <= self.conf <= 1.0:
            raise InputError(f"--conf must be in [0, 1], got {self.conf:g}", fix="confidences are in [0, 1]; try 0.5")
        if self.num_src < 1:
            raise InputError(f"--num-src must be at least 1, got {self.num_src}")
        for name in ("pix_base", "depth_base", "max_reproj", "max_depth_diff"):
            if not getattr(self, name) > 0:
                raise InputError(f"{option_name(name)} must be positive, got {getattr(self, name)}",
                                 fix="it is a consistency threshold; see --help for the default")
        if self.min_views < 1:
            raise InputError(f"--min-views must be at least 1, got {self.min_views}")
        if not self.max_spread >= 0:
            raise InputError(f"--max-spread must be non-negative, got {self.max_spread}",
                             fix="the default is 0.05")
        if not 0.0 < self.mark_radius <= 2.0:
            raise InputError(f"--mark-radius must be in (0, 2] pixels, got {self.mark_radius}",
                             fix="1 marks the pixels a depth was read from; 0.5 the nearest only")
        if self.voxel is not None and not self.voxel > 0:
            raise InputError(f"--voxel must be positive, got {self.voxel}")
