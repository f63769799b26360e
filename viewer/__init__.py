"""The browser viewer of mvsrecon (``mvsrecon view``, ``run --view``, ``infer --view``), built on viser.

It sits beside ``cli/`` and, like it, draws: it reads the files the stages write and the progress
events (:class:`mvsrecon.stage.Event`) the pipeline emits, and never changes what a run writes.
``mvsrecon/`` never imports it (``tests/test_layers.py``). viser is the optional extra
``mvsrecon[view]``; only :func:`import_viser` imports it, so the rest of this package (what a folder
holds, the options) loads without it.
"""
from __future__ import annotations

from mvsrecon.errors import DependencyError

INSTALL = "pip install 'mvsrecon[view]'"


def import_viser():
    """The viser module, or a DependencyError naming the pip command that installs it."""
    try:
        import viser  # noqa: PLC0415
    except ImportError as e:
        raise DependencyError(f"the viewer needs the viser package, which is not importable ({e})",
                              fix=f"install it: {INSTALL}") from e
    return viser
