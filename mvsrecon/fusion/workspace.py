"""The maps of a depth workspace (:mod:`mvsrecon.depth.workspace`) as fusion holds them: a bounded
cache of torch tensors (:class:`MapCache`) or fixed slots of arrays for the CPU kernels
(:class:`ViewBank`). Images are resized to their view's size when they differ.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..depth.workspace import confidence_path, depth_path, image_file, normal_path
from ..errors import FormatError
from ..geometry.consistency import MAX_SPREAD
from ..scene.model import Scene, View


@dataclass
class ViewMaps:
    """The maps of one view as torch tensors on the fusion device."""

    depth: torch.Tensor
    """(H,W) z-depth, 0 = invalid."""
    confidence: torch.Tensor
    """(H,W) in [0,1] (all ones when the workspace has no confidence map for the view)."""
    attr: torch.Tensor
    """(H,W,C) float, channels last: rgb (0..255), confidence, and with normals the unit normal
    in the camera frame (C = 7, else 4): what a fused point averages, in one row per pixel."""

    _as_source: dict = field(default_factory=dict, repr=False)

    def as_source(self, min_confidence: float | None = None, max_spread: float = MAX_SPREAD):
        """(depth (1,H,W), DepthLookup of it with ``max_spread``) as a source view reads it,
        computed once per view: the depth itself, or with ``min_confidence`` only its pixels at or
        above that confidence."""
        key = (min_confidence, max_spread)
        if key not in self._as_source:
            from ..geometry.consistency import depth_lookup

            d = self.depth
            if min_confidence is not None:
                d = torch.where(self.confidence >= min_confidence, d, torch.zeros_like(d))
            d = d.unsqueeze(0)  # 1,H,W
            self._as_source[key] = (d, depth_lookup(d, max_spread))
        return self._as_source[key]

    @property
    def nbytes(self) -> int:
        tensors = [self.depth, self.confidence, self.attr]
        for d, (inv, smooth) in self._as_source.values():
            tensors += [inv, smooth] + ([d] if d.data_ptr() != self.depth.data_ptr() else [])
        return sum(t.numel() * t.element_size() for t in tensors)


def read_view_arrays(view: View, root: Path, *, want_normals: bool,
                     out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The maps of one view: depth (H,W) float (0 = invalid; NaN, inf and negative values read as
    invalid), rgb (H,W,3) uint8 and attr (H,W,A) float: the confidence (ones without a
    confidence map) and, with normals (A = 4), the unit normal in the camera frame. ``out``: the
    three arrays to read into (a bank's slots: each file's data is copied once, from the file's
    bytes into place), else new arrays (float32). FormatError when a map's size is not the view's."""
    from ..io.images import read_image
    from ..io.pfm import read_pfm

    shape = (view.height, view.width)
    if out is None:
        out = (np.zeros(shape, np.float32), np.zeros((*shape, 3), np.uint8),
               np.zeros((*shape, 4 if want_normals else 1), np.float32))
    depth, rgb, attr = out
    fix = ("rerun `mvsrecon infer WORKSPACE --overwrite` so that the maps match scene.json "
           "(every map must have the size of its view)")
    native = lambda a: a if a.dtype.isnative else a.astype(np.float32)  # noqa: E731   big-endian PFMs

    def read_map(path: Path, what: str) -> np.ndarray:
        try:
            return read_pfm(path, copy=False)
        except FormatError as e:
            raise FormatError(f"the {what} map of view {view.name} is damaged ({e.message})", path,
                              "rerun the `mvsrecon infer` (or `run`) command that made this workspace: "
                              "it checks every view's files and redoes the damaged ones") from e

    path = depth_path(root, view.name)
    d_raw = read_map(path, "depth")
    if d_raw.ndim != 2 or d_raw.shape != shape:
        raise FormatError(f"depth map is {d_raw.shape[1] if d_raw.ndim > 1 else '?'}x{d_raw.shape[0]} "
                          f"but scene.json says {view.width}x{view.height} for view {view.name}", path, fix)
    c_raw = np.zeros((0, 0), np.float32)
    cpath = confidence_path(root, view.name)
    if cpath.is_file():
        c_raw = read_map(cpath, "confidence")
        if c_raw.shape != shape:
            raise FormatError(f"confidence map is {c_raw.shape[1] if c_raw.ndim > 1 else '?'}x{c_raw.shape[0]} "
                              f"but scene.json says {view.width}x{view.height} for view {view.name}", cpath, fix)
    n_raw = np.zeros((0, 0, 3), np.float32)
    if want_normals:
        npath = normal_path(root, view.name)
        n_raw = read_map(npath, "normal")
        if n_raw.shape != (*shape, 3):
            raise FormatError(f"normal map has shape {n_raw.shape}, expected ({view.height}, {view.width}, 3) "
                              f"for view {view.name}", npath, fix)
    img = read_image(image_file(view, root))
    if img.shape[:2] != shape:
        import cv2

        img = cv2.resize(img, (view.width, view.height), interpolation=cv2.INTER_AREA)
    from .kernels import assemble_view

    assemble_view(native(d_raw), native(c_raw), native(n_raw), img, depth, rgb, attr)
    return depth, rgb, attr


def _read_view(view: View, root: Path, *, want_normals: bool, device, dtype) -> ViewMaps:
    depth, rgb, attr = read_view_arrays(view, root, want_normals=want_normals)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype)  # noqa: E731
    return ViewMaps(depth=t(depth), confidence=t(attr[..., 0]), attr=t(np.concatenate([rgb, attr], axis=-1)))


class MapCache:
    """LRU cache of loaded views (at most ``capacity`` in memory at once)."""

    def __init__(self, scene: Scene, root: Path, *, capacity: int, want_normals: bool, device,
                 dtype=torch.float32):
        self.scene, self.root = scene, Path(root)
        self.capacity = max(1, int(capacity))
        self.want_normals = want_normals
        self.device, self.dtype = device, dtype
        self._cache: OrderedDict[int, ViewMaps] = OrderedDict()
        self.loads = 0
        self.peak_bytes = 0

    def get(self, index: int) -> ViewMaps:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        maps = _read_view(self.scene.views[index], self.root, want_normals=self.want_normals,
                          device=self.device, dtype=self.dtype)
        self.loads += 1
        self._cache[index] = maps
        while len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        self.note_peak()
        return maps

    def note_peak(self) -> None:
        """Update ``peak_bytes`` with what the cached views hold now."""
        self.peak_bytes = max(self.peak_bytes, sum(m.nbytes for m in self._cache.values()))


class ViewBank:
    """The views the CPU kernels read, in a fixed number of slots of preallocated arrays.

    Slot arrays are sized to the largest view: depth (B,Hm,Wm), the signed inverse depth a
    source is read through (``DepthLookup`` in one array, see :func:`.kernels.signed_inverse`;
    with ``source_min_confidence`` only the pixels at or above that confidence), the colour
    (B,Hm,Wm,3) uint8 and the attributes (B,Hm,Wm,A): confidence (also :attr:`confidence`) and,
    with normals (A = 4), the normal; 4 * (2 + A) + 3 bytes per pixel. :meth:`load` brings a set
    of views into slots, reusing the least recently used slots of other views, so memory is
    ``slots`` views however many the scene has.
    """

    def __init__(self, scene: Scene, root: Path, views: list[int], *, slots: int, want_normals: bool,
                 source_min_confidence: float | None = None, max_spread: float = MAX_SPREAD,
                 dtype=np.float32):
        self.scene, self.root = scene, Path(root)
        self.max_spread = max_spread
        self.want_normals = want_normals
        self.min_conf = source_min_confidence
        self.slots = max(1, min(int(slots), len(views)))
        Hm = max(scene.views[i].height for i in views)
        Wm = max(scene.views[i].width for i in views)
        A = 4 if want_normals else 1
        B = self.slots

        # np.zeros (calloc), not np.empty: numpy asks for transparent huge pages on the large
        # blocks np.empty takes from malloc, and where the kernel backs them slowly the first
        # touch of the bank costs more than the fusion itself
        self.depth = np.zeros((B, Hm, Wm), dtype)
        self.inv = np.zeros((B, Hm, Wm), dtype)  # signed: see kernels.signed_inverse
        self.rgb = np.zeros((B, Hm, Wm, 3), np.uint8)
        self.attr = np.zeros((B, Hm, Wm, A), dtype)
        self._slot: OrderedDict[int, int] = OrderedDict()  # view -> slot, least recently used first
        self.loads = 0
        self.peak_bytes = 0
        self._bytes_per_pixel = (2 + A) * self.depth.itemsize + 3

    @property
    def confidence(self) -> np.ndarray:
        """(B,Hm,Wm) the confidence maps (a view of ``attr``)."""
        return self.attr[..., 0]

    def load(self, views: list[int]) -> np.ndarray:
        """Bring ``views`` into slots (at most ``slots`` views); returns their slots (len(views),) int64."""
        wanted = list(dict.fromkeys(views))
        if len(wanted) > self.slots:
            raise ValueError(f"{len(wanted)} views do not fit in {self.slots} slots")
        for i in wanted:
            if i in self._slot:
                self._slot.move_to_end(i)
        missing = [i for i in wanted if i not in self._slot]
        for i in missing:
            if len(self._slot) < self.slots:
                slot = len(self._slot)
            else:
                victim = next(v for v in self._slot if v not in wanted)
                slot = self._slot.pop(victim)
            self._slot[i] = slot
        for i in missing:
            self._fill(self._slot[i], i)
        used = sum(self.scene.views[i].height * self.scene.views[i].width for i in self._slot)
        self.peak_bytes = max(self.peak_bytes, used * self._bytes_per_pixel)
        return np.asarray([self._slot[i] for i in views], np.int64)

    def size(self, index: int) -> tuple[int, int]:
        v = self.scene.views[index]
        return v.height, v.width

    def _fill(self, slot: int, index: int) -> None:
        from ..geometry.consistency import depth_lookup
        from .kernels import signed_inverse

        h, w = self.size(index)
        if (h, w) != self.depth.shape[1:]:  # a smaller view: nothing of the slot's last view stays
            for bank in (self.depth, self.inv, self.rgb, self.attr):
                bank[slot] = 0
        out = (self.depth[slot, :h, :w], self.rgb[slot, :h, :w], self.attr[slot, :h, :w])
        depth, _, attr = read_view_arrays(self.scene.views[index], self.root, want_normals=self.want_normals, out=out)
        src = depth if self.min_conf is None else np.where(attr[..., 0] >= self.min_conf, depth, 0).astype(depth.dtype)
        inv, smooth = depth_lookup(torch.from_numpy(np.ascontiguousarray(src))[None], self.max_spread)
        self.inv[slot, :h, :w] = signed_inverse(inv[0].numpy(), smooth[0].numpy())
        self.loads += 1
