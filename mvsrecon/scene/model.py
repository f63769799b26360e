"""Scene model shared by every stage.

Conventions (everywhere in mvsrecon):

* ``K`` is the 3×3 pinhole matrix in **pixel coordinates whose origin is the centre of the
  top-left pixel** (OpenCV convention; COLMAP puts that centre at (0.5, 0.5), so the COLMAP
  readers/writers shift the principal point by 0.5).
* ``T`` is the 4×4 **world-to-camera** pose: ``x_cam = T[:3,:3] @ x_world + T[:3,3]``,
  camera looking down +z, x right, y down.
* Depth is z-depth in the camera frame, in world units; 0 means "no depth".
* ``sources`` are ranked source views as ``(index into Scene.views, score)``, best first.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class View:
    """One posed image."""

    name: str
    """Image file name relative to the scene's image folder (e.g. ``"0001.png"``)."""
    image_path: Path
    """Absolute or workspace-relative path of the (undistorted) image."""
    width: int
    height: int
    K: np.ndarray
    """(3,3) float64 intrinsics, top-left pixel centre at (0,0)."""
    T: np.ndarray
    """(4,4) float64 world-to-camera pose."""
    depth_range: tuple[float, float] | None = None
    """(near, far) z-depth range of the surfaces this view sees, or None if unknown."""
    sources: list[tuple[int, float]] = field(default_factory=list)
    """Ranked source views: (index into ``Scene.views``, view-selection score), best first."""
    point_ids: np.ndarray | None = None
    """(M,) int64 indices into ``Scene.points`` of the sparse points this view observes."""
    camera_id: int | None = None
    """COLMAP camera id, when the view came from a COLMAP model."""

    def __post_init__(self) -> None:
        self.image_path = Path(self.image_path)
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.T = np.asarray(self.T, dtype=np.float64).reshape(4, 4)

    @property
    def R(self) -> np.ndarray:
        """(3,3) world-to-camera rotation."""
        return self.T[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """(3,) world-to-camera translation."""
        return self.T[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height


@dataclass
class Scene:
    """An ordered list of views, plus the sparse points they observe (if known)."""

    views: list[View]
    points: np.ndarray | None = None
    """(P,3) float64 sparse 3D points in world coordinates, or None."""
    point_colors: np.ndarray | None = None
    """(P,3) uint8 colours of the sparse points, or None."""
    root: Path | None = None
    """Folder the scene was loaded from, if any."""

    def __len__(self) -> int:
        return len(self.views)

    def index(self, name: str) -> int:
        """Position of the view whose image is called ``name``."""
        for i, v in enumerate(self.views):
            if v.name == name:
                return i
        raise KeyError(name)

    def view(self, name: str) -> View:
        return self.views[self.index(name)]
