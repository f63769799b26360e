"""File formats only: COLMAP sparse models and dense maps, MVSNet folders, PFM, PLY, images.

Each format lives in its own module; the common entry points are re-exported here. The COLMAP
model functions import pycolmap, so they are loaded on first use.
"""
from __future__ import annotations

from .atomic import atomic_path, write_bytes_atomic, write_json_atomic, write_text_atomic
from .colmap_dense import read_colmap_array, write_colmap_array
from .images import IMAGE_EXTENSIONS, image_size, list_images, read_image, write_image
from .mvsnet import MvsnetCam, read_cam_file, read_pair_file, write_cam_file, write_pair_file
from .pfm import read_pfm, write_pfm
from .ply import read_ply, write_mesh_ply, write_ply

_COLMAP_MODEL = ("read_colmap_model", "write_reconstruction")


def __getattr__(name: str):
    if name in _COLMAP_MODEL:
        from . import colmap_model  # noqa: PLC0415

        return getattr(colmap_model, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "atomic_path", "write_bytes_atomic", "write_json_atomic", "write_text_atomic",
    "read_colmap_array", "write_colmap_array",
    "IMAGE_EXTENSIONS", "image_size", "list_images", "read_image", "write_image",
    "MvsnetCam", "read_cam_file", "read_pair_file", "write_cam_file", "write_pair_file",
    "read_pfm", "write_pfm",
    "read_ply", "write_mesh_ply", "write_ply",
    *_COLMAP_MODEL,
]
