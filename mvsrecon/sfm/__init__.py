"""Structure from motion with pycolmap: photos in, camera poses and a COLMAP dense workspace out.

One job per module: :mod:`.intake` checks the photos, :mod:`.colmap` drives pycolmap,
:mod:`.config` holds the options, :mod:`.stage` runs them as the cached, resumable ``sfm`` stage.
"""
from .config import SfMConfig
from .stage import SfMSummary, run_sfm

__all__ = ["SfMConfig", "SfMSummary", "run_sfm"]
