"""Structure from motion with pycolmap: photos in, camera poses and a COLMAP dense workspace out.

One job per module: :mod:`.intake` collects and checks the photos (EXIF upright copies, the
folder's fingerprint), :mod:`.colmap` drives pycolmap (features, matching, mapping,
undistortion), :mod:`.config` holds the options and :mod:`.stage` runs it all as the cached,
resumable ``sfm`` stage (:func:`run_sfm`), pycolmap in a child process that Ctrl-C kills.
"""
from .config import SfMConfig
from .stage import STAGE, SfMSummary, run_sfm

__all__ = ["STAGE", "SfMConfig", "SfMSummary", "run_sfm"]
