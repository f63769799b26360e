"""The MVSFormer network (both variants), its building blocks and the official key table.

``build_mvsformer(variant)`` -> ``MVSFormer``; ``load_official_state_dict(model, sd)`` loads
official weights strictly (``keymap.py``); ``variants.py`` holds the one row per variant.
Downloading/verifying checkpoints lives in ``weights.py``.
"""
from .keymap import load_official_state_dict, official_to_ours, ours_to_official
from .mvsformer import PAD_MULTIPLE, DebugRecord, MVSFormer, build_mvsformer, make_proj, normalize_image
from .variants import VARIANTS, Variant, get_variant

__all__ = ["build_mvsformer", "load_official_state_dict", "official_to_ours", "ours_to_official", "MVSFormer",
           "Variant", "VARIANTS", "get_variant", "DebugRecord", "PAD_MULTIPLE", "make_proj", "normalize_image"]
