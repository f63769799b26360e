"""Which photo pairs SfM matches: one plan for every matcher, computed before any matching.

:func:`plan_pairs` turns ``conf.matcher`` into a list of image-name pairs in a fixed order
(by image id, smaller id first, sorted), so that local matching (:func:`.colmap.match_features`)
and a cluster executor match exactly the same pairs:

* ``exhaustive`` - every pair, n(n-1)/2;
* ``sequential`` - each photo with the next ``sequential_overlap`` in name order (video
  frames), plus loop closure by retrieval when ``vocab_tree`` names a vocabulary;
* ``vocabtree`` - each photo with its ``num_neighbors`` most similar photos by a vocabulary
  tree (COLMAP's visual index: visual words with Hamming embedding), about n * num_neighbors
  / 2 pairs; the tree is ``vocab_tree``, or one built from the photos' own SIFT descriptors
  and cached as ``work_dir/vocab_tree.bin`` (built once; reused while the photos' features are
  the same);
* ``spatial`` - each photo with its ``num_neighbors`` nearest photos by the GPS position in
  its EXIF (COLMAP reads it into the database's pose priors when it imports the photos);
* ``auto`` - exhaustive up to :data:`AUTO_EXHAUSTIVE_MAX_IMAGES` photos, vocabtree above.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, SfMError
from ..io.atomic import atomic_path, write_json_atomic
from ..utils.lazy import import_pycolmap
from .config import AUTO_EXHAUSTIVE_MAX_IMAGES, SfMConfig

VOCAB_TREE = "vocab_tree.bin"
"""The vocabulary built from the photos, in the SfM output folder."""
VOCAB_TREE_KEY = "vocab_tree.json"
"""Beside it: what it was built from (its cache key), written after the tree."""
VOCAB_MAX_DESCRIPTORS = 200_000
"""Descriptors the vocabulary is clustered from (the same share of every photo's, seeded)."""
VOCAB_MAX_WORDS = 4096
"""Visual words of a built vocabulary (fewer for few descriptors: one word per 50 descriptors)."""
VOCAB_ITERATIONS = 10
"""k-means iterations when building the vocabulary (one round)."""
VOCAB_VERSION = 1
"""Bump when the same photos would build another vocabulary (keeps old caches honest)."""


def resolve_matcher(conf: SfMConfig, num_images: int) -> str:
    """The matcher that runs: ``conf.matcher``, with ``auto`` decided by the number of photos."""
    if conf.matcher != "auto":
        return conf.matcher
    return "exhaustive" if num_images <= AUTO_EXHAUSTIVE_MAX_IMAGES else "vocabtree"


def _names_by_id(db: Any) -> dict[int, str]:
    return {int(im.image_id): im.name for im in db.read_all_images()}


def plan_pairs(database: str | Path, conf: SfMConfig, work_dir: str | Path) -> list[tuple[str, str]]:
    """The image-name pairs to match for ``conf.matcher`` over the images of ``database`` (their
    features extracted), each pair (smaller image id, larger), sorted by id, no duplicates.

    Builds (or reuses) ``work_dir/vocab_tree.bin`` for vocabtree without ``conf.vocab_tree``.
    Raises InputError for spatial matching without GPS positions, SfMError for a vocabulary
    that pycolmap cannot read.
    """
    pycolmap = import_pycolmap()
    db = pycolmap.Database.open(str(database))
    try:
        names = _names_by_id(db)
        matcher = resolve_matcher(conf, len(names))
        if matcher == "exhaustive":
            ids = sorted(names)
            pairs = [(a, b) for i, a in enumerate(ids) for b in ids[i + 1:]]
        elif matcher == "sequential":
            opts = pycolmap.SequentialPairingOptions()
            opts.overlap = conf.sequential_overlap
            opts.num_threads = 1  # (its loop closure queries the vocabulary: one thread, repeatable)
            if conf.vocab_tree:
                opts.loop_detection = True
                opts.vocab_tree_path = str(_readable_tree(conf.vocab_tree))
                opts.loop_detection_num_images = conf.num_neighbors
            pairs = pycolmap.SequentialPairGenerator(opts, db).all_pairs()
        elif matcher == "vocabtree":
            tree = _readable_tree(conf.vocab_tree) if conf.vocab_tree else build_vocab_tree(db, conf, work_dir)
            opts = pycolmap.VocabTreePairingOptions()
            opts.vocab_tree_path = str(tree)
            opts.num_images = conf.num_neighbors + 1  # the photo itself comes back first
            opts.num_threads = 1  # parallel queries change the pairs from run to run; one thread is as fast here
            pairs = pycolmap.VocabTreePairGenerator(opts, db).all_pairs()
        elif matcher == "spatial":
            require_gps(database, db)
            opts = pycolmap.SpatialPairingOptions()
            opts.max_num_neighbors = conf.num_neighbors
            opts.num_threads = conf.pycolmap_threads
            pairs = pycolmap.SpatialPairGenerator(opts, db).all_pairs()
        else:  # validate() keeps this out
            raise InputError(f"unknown --matcher {conf.matcher!r}")
    finally:
        db.close()
    unique = sorted({(min(a, b), max(a, b)) for a, b in pairs if a != b and a in names and b in names})
    return [(names[a], names[b]) for a, b in unique]


def write_pairs(pairs: list[tuple[str, str]], path: str | Path) -> Path:
    """Write ``pairs`` as COLMAP's match list (one ``name1 name2`` per line), atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def _readable_tree(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise InputError("--vocab-tree: no such file", path,
                         "give a COLMAP vocabulary tree file, or leave --vocab-tree out to build one from the photos")
    return path


def require_gps(database: str | Path, db: Any = None) -> None:
    """InputError unless some photo of ``database`` has a GPS position (a pose prior with a
    position, which COLMAP reads from the EXIF when it imports the photos)."""
    pycolmap = import_pycolmap()
    own = db is None
    db = pycolmap.Database.open(str(database)) if own else db
    try:
        with_gps = [p for p in db.read_all_pose_priors() if p.has_position()]
        num_images = db.num_images()
    finally:
        if own:
            db.close()
    if not with_gps:
        raise InputError(f"--matcher spatial needs GPS positions in the photos' EXIF; none of the "
                         f"{num_images} photos has one", Path(database).parent,
                         "use --matcher vocabtree (or auto), or photos that carry GPS tags")


def _tree_key(db: Any, conf: SfMConfig, names: dict[int, str]) -> dict:
    """What a built vocabulary depends on: the photos and their descriptor counts, the seed and
    the build settings."""
    h = hashlib.sha256()
    for i in sorted(names):
        h.update(f"{names[i]}\0{db.num_descriptors_for_image(i)}\n".encode())
    return {"version": VOCAB_VERSION, "features": h.hexdigest()[:16], "seed": conf.seed,
            "max_descriptors": VOCAB_MAX_DESCRIPTORS, "max_words": VOCAB_MAX_WORDS,
            "iterations": VOCAB_ITERATIONS}


def build_vocab_tree(db: Any, conf: SfMConfig, work_dir: str | Path) -> Path:
    """``work_dir/vocab_tree.bin``: a vocabulary clustered from the photos' own SIFT descriptors
    (an equal, seeded share of every photo's, at most VOCAB_MAX_DESCRIPTORS), built once and
    reused while ``vocab_tree.json`` says it came from the same features and settings."""
    pycolmap = import_pycolmap()
    work_dir = Path(work_dir)
    tree, meta = work_dir / VOCAB_TREE, work_dir / VOCAB_TREE_KEY
    names = _names_by_id(db)
    key = _tree_key(db, conf, names)
    if tree.is_file() and meta.is_file():
        try:
            if json.loads(meta.read_text()).get("key") == key:
                return tree
        except (OSError, ValueError):
            pass
    rng = np.random.default_rng([conf.seed, 25])
    per_image = max(1, VOCAB_MAX_DESCRIPTORS // max(len(names), 1))
    chunks = []
    for i in sorted(names):
        if not db.exists_descriptors(i):
            continue
        d = db.read_descriptors(i).to_float().data  # N,128 float32
        if len(d) > per_image:
            d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
        chunks.append(d)
    descriptors = np.ascontiguousarray(np.concatenate(chunks) if chunks else np.zeros((0, 128), np.float32))
    words = int(min(VOCAB_MAX_WORDS, len(descriptors) // 50))
    if words < 16:
        raise SfMError(f"too few SIFT features ({len(descriptors)}) to build a vocabulary tree", work_dir,
                       "use --matcher exhaustive for so few or so featureless photos")
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words = words
    options.num_iterations = VOCAB_ITERATIONS
    options.num_rounds = 1
    options.num_threads = 1  # faiss's threaded k-means clusters differently run to run; 1 thread: 22 s vs 21 s
    pycolmap.set_random_seed(conf.seed)  # the Hamming-embedding projection is drawn from COLMAP's PRNG
    index = pycolmap.VisualIndex.create(128, 64)
    index.build(options, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, descriptors))
    meta.unlink(missing_ok=True)  # a kill from here on leaves no key that vouches for a half tree
    with atomic_path(tree) as tmp:
        index.write(str(tmp))
    write_json_atomic(meta, {"key": key, "descriptors": len(descriptors), "words": words})
    return tree
