"""Lazy imports of heavy or system-dependent packages, with errors that say how to fix them."""
from __future__ import annotations

import signal
import threading

from ..errors import STOP_SIGNALS, DependencyError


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
    """The pycolmap module, imported on first use (keeps `import mvsrecon` and `mvsrecon --help` fast).

    Importing pycolmap installs glog's failure signal handler, which also takes SIGTERM: a
    ``kill`` then prints a native stack dump and bypasses Python's handler. pycolmap has no
    setting against it, so the Python-level handlers of :data:`STOP_SIGNALS` (what
    ``signal.getsignal`` reports, which glog's native handler does not change) are installed
    again after the import. Signal handlers can only be set in the main thread: an import from
    another thread leaves them as glog set them.
    """
    import pycolmap  # noqa: PLC0415

    if threading.current_thread() is threading.main_thread():
        for signum in STOP_SIGNALS:
            handler = signal.getsignal(signum)
            if handler is not None:  # None: set by native code before Python knew it; leave it
                signal.signal(signum, handler)
    return pycolmap
