"""Lazy imports of heavy or system-dependent packages, with errors that say how to fix them."""
from __future__ import annotations

from ..errors import DependencyError


def import_open3d():
    """Import open3d, or raise DependencyError naming the missing system library."""
    try:
        import open3d  # noqa: PLC0415
    except ImportError as e:
        msg = str(e)
        if "libusb" in msg:
            raise DependencyError(
                f"open3d cannot load the system library libusb-1.0 ({msg})",
                fix="install it: sudo apt-get install libusb-1.0-0",
            ) from e
        raise DependencyError(f"open3d is not importable ({msg})",
                              fix="pip install open3d (and on Debian/Ubuntu: sudo apt-get install libusb-1.0-0)") from e
    return open3d


def import_pycolmap():
    """The pycolmap module, imported on first use (keeps `import mvsrecon` and `mvsrecon --help` fast)."""
    import pycolmap  # noqa: PLC0415

    return pycolmap
