"""SfM's feature extraction and matching on a Ray cluster (``--executor ray``): no shared disk.

Each worker task runs the same pycolmap call as a local run, on a temporary database of its own:
a *skeleton* of the driver's database (its camera, rig, frame and image rows, without features or
matches, so image and camera ids are the driver's) plus what the task needs.

* extraction, one task per photo: the photo's bytes go once through the object store, the worker
  writes them into a temporary folder and runs ``pycolmap.extract_features`` on that one photo
  with the local run's options (one thread), and returns the rows COLMAP wrote (keypoints,
  descriptors);
* matching, one task per batch of pairs between two blocks of :data:`BLOCK` photos: the driver puts
  each photo's feature rows into the object store once, a task gets those of its batch's photos, runs
  ``pycolmap.match_image_pairs`` on the batch's pairs with the local run's matching and
  verification options (one thread, the same RANSAC seed) and returns the rows of the matches
  and two-view geometries.

The driver alone writes ``database.db``: the rows exactly as the worker's COLMAP wrote them (so
the database is byte for byte a local run's), one transaction per photo or batch as results
arrive. A killed run resumes at that grain: photos whose keypoints and descriptors are in the
database, and pairs with both matches and a two-view geometry, are skipped, as COLMAP skips
them locally. A task whose worker dies (its process or node) is run again by Ray, up to
:data:`TASK_RETRIES` times: a worker killed mid-photo costs that photo.

Why per-pair results do not depend on where or in which order pairs run: COLMAP reseeds its
RANSAC with ``random_seed`` at every estimation (``optim/ransac.h``, ``loransac.h``, since COLMAP
3.13; the thread offset it adds is that of RANSAC's own threads, and the matcher runs the
verification's RANSAC on one), its CPU SIFT matcher builds each photo's descriptor index on one
thread with a fixed k-means seed, and extraction works on one photo at a time. ``tests/test_sfm_cluster.py`` holds a
local run under a competing CPU load to the same database.
"""
from __future__ import annotations

import collections
import contextlib
import os
import sqlite3
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from ..errors import InputError, SfMError
from ..utils.lazy import import_pycolmap
from ..utils.ray_cluster import joined
from .config import SfMConfig
from .intake import ImageSet

FEATURE_TABLES = ("keypoints", "descriptors")
MATCH_TABLES = ("matches", "two_view_geometries")
BLOCK = 8
"""Photos per block of the image order: a matching task gets the pairs between two blocks (at most
``BLOCK**2`` pairs of at most ``2 * BLOCK`` photos). A task builds the descriptor index of each of
its photos again (a local run builds each once), so a batch should share its photos: for 100
photos matched exhaustively, batches of 32 pairs in the pair list's order build 4,879 indices,
blocks of 8 build 1,300 (0.26 per pair; a local run 100)."""
TASK_RETRIES = 3
"""Times Ray runs a task again whose worker died (the task then fails the stage, naming its items)."""
IN_FLIGHT_PER_CPU = 2
"""Tasks kept submitted per CPU of the cluster: the next task's inputs travel while one runs."""

Rows = dict[str, tuple[list[str], list[tuple]]]
"""table -> (column names, rows): rows of a COLMAP database, as its own code wrote them."""


# ----------------------------------------------------------------------------- the database


def _connect(database: str | Path) -> sqlite3.Connection:
    return sqlite3.connect(database, timeout=60, isolation_level=None)  # transactions opened explicitly


def image_ids(database: str | Path) -> dict[str, int]:
    """Image name -> id of a COLMAP database."""
    con = _connect(database)
    try:
        return dict(con.execute("SELECT name, image_id FROM images"))
    finally:
        con.close()


def _ids_and_done(database: str | Path, column: str, tables: Sequence[str]) -> tuple[dict[str, int], set[int]]:
    """Image name -> id, and the ``column`` values (image or pair ids) that every one of ``tables`` holds."""
    con = _connect(database)
    try:
        ids = dict(con.execute("SELECT name, image_id FROM images"))
        done = set.intersection(*({v for (v,) in con.execute(f"SELECT {column} FROM {t}")} for t in tables))
    finally:
        con.close()
    return ids, done


def without_features(database: str | Path, names: Sequence[str]) -> list[str]:
    """The ``names`` whose keypoints or descriptors are missing: what COLMAP's extractor would
    extract (it skips an image that has both)."""
    ids, done = _ids_and_done(database, "image_id", FEATURE_TABLES)
    return [n for n in names if ids.get(n) not in done]


def _pair_id(id1: int, id2: int) -> int:
    return int(import_pycolmap().image_pair_to_pair_id(id1, id2))


def unmatched(database: str | Path, pairs: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """The ``pairs`` (first of each repeated pair kept) without both matches and a two-view
    geometry in the database: what COLMAP's matcher would match (it skips a pair that has both)."""
    ids, done = _ids_and_done(database, "pair_id", MATCH_TABLES)
    todo, seen = [], set()
    for a, b in pairs:
        pair = _pair_id(ids[a], ids[b])
        if a != b and pair not in done and pair not in seen:
            seen.add(pair)
            todo.append((a, b))
    return todo


def skeleton(database: str | Path) -> bytes:
    """``database`` without its feature and match rows, as the bytes of an SQLite file: what a
    worker's temporary database starts from (the driver's camera, rig, frame and image ids)."""
    src, mem = sqlite3.connect(database), sqlite3.connect(":memory:")
    try:
        src.backup(mem)
        with mem:
            for table in FEATURE_TABLES + MATCH_TABLES:
                mem.execute(f"DELETE FROM {table}")
        mem.execute("VACUUM")
        return mem.serialize()
    finally:
        src.close()
        mem.close()


def read_rows(con: sqlite3.Connection, table: str, where: str = "", args: Sequence = ()) -> tuple[list[str], list[tuple]]:
    cur = con.execute(f"SELECT * FROM {table} {where}", args)
    return [d[0] for d in cur.description], cur.fetchall()


def insert_rows(con: sqlite3.Connection, rows: Rows, *, replace: bool) -> None:
    """Insert ``rows`` (in the caller's transaction); an existing row is replaced or kept."""
    verb = "INSERT OR REPLACE" if replace else "INSERT OR IGNORE"
    for table, (columns, values) in rows.items():
        if values:
            con.executemany(f"{verb} INTO {table} ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})",
                            values)


# ----------------------------------------------------------------------------- the worker tasks


def _worker_id() -> str:
    import ray

    return f"{ray.util.get_node_ip_address()}:{os.getpid()}"


def _quiet_colmap() -> None:
    """COLMAP's per-photo INFO log would fill the worker's log files: warnings and errors only."""
    pycolmap = import_pycolmap()
    pycolmap.logging.minloglevel = pycolmap.logging.WARNING


def extract_photo(skeleton_db: bytes, name: str, photo: bytes, conf: SfMConfig) -> dict:
    """On a worker: the keypoint and descriptor rows COLMAP writes for photo ``name`` (its bytes:
    ``photo``), extracted as :func:`~mvsrecon.sfm.colmap.extract_features` extracts locally."""
    from .colmap import camera_mode, extraction_options, reader_options

    pycolmap = import_pycolmap()
    _quiet_colmap()
    with tempfile.TemporaryDirectory(prefix="mvsrecon-extract-") as tmp:
        database, folder = Path(tmp) / "database.db", Path(tmp) / "images"
        database.write_bytes(skeleton_db)
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(photo)
        pycolmap.extract_features(database, folder, image_names=[name], camera_mode=camera_mode(conf, database),
                                  reader_options=reader_options(conf), extraction_options=extraction_options(conf, 1),
                                  device=pycolmap.Device.cpu)
        con = sqlite3.connect(database)
        try:
            (image_id,) = con.execute("SELECT image_id FROM images WHERE name = ?", (name,)).fetchone()
            rows = {t: read_rows(con, t, "WHERE image_id = ?", (image_id,)) for t in FEATURE_TABLES}
        finally:
            con.close()
    return {"rows": rows, "worker": _worker_id(), "pycolmap": pycolmap.__version__}


def match_pairs(skeleton_db: bytes, pairs: list[tuple[str, str]], conf: SfMConfig, *features: Rows) -> dict:
    """On a worker: the match and two-view geometry rows COLMAP writes for ``pairs``, matched and
    verified as :func:`~mvsrecon.sfm.colmap.match_features` does locally; ``features`` are the
    feature rows of the photos of ``pairs``."""
    from .colmap import matching_options

    pycolmap = import_pycolmap()
    _quiet_colmap()
    with tempfile.TemporaryDirectory(prefix="mvsrecon-match-") as tmp:
        database, pair_list = Path(tmp) / "database.db", Path(tmp) / "pairs.txt"
        database.write_bytes(skeleton_db)
        pair_list.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        con = sqlite3.connect(database)
        try:
            with con:
                for rows in features:
                    insert_rows(con, rows, replace=False)
        finally:
            con.close()
        matching, verification = matching_options(conf, 1)
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = pair_list
        pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
        con = sqlite3.connect(database)
        try:
            rows = {t: read_rows(con, t) for t in MATCH_TABLES}
        finally:
            con.close()
    return {"rows": rows, "worker": _worker_id(), "pycolmap": pycolmap.__version__}


# ----------------------------------------------------------------------------- the driver


class _Driver:
    """Submits tasks to the cluster, at most ``in_flight`` at once, and yields their results in
    the order they finish; checks every worker runs this machine's pycolmap."""

    def __init__(self, ray: Any):
        self.ray = ray
        resources = ray.cluster_resources()
        if resources.get("CPU", 0) < 1:
            raise InputError(f"the Ray cluster has no CPU for SfM's tasks (cluster resources: {resources})",
                             fix="add nodes with `ray start --address HEAD:PORT`")
        self.in_flight = int(resources["CPU"]) * IN_FLIGHT_PER_CPU
        self.pycolmap = import_pycolmap().__version__
        self.workers: dict[str, collections.Counter] = {}

    def remote(self, fn: Callable) -> Any:
        return self.ray.remote(num_cpus=1, max_retries=TASK_RETRIES, retry_exceptions=False)(fn)

    def results(self, jobs: Iterable[tuple[Any, Callable[[], Any]]], what: str) -> Iterator[tuple[Any, dict]]:
        """(job, result) of every ``(job, submit)`` of ``jobs``, ``submit()`` giving the task's ref;
        ``what`` (photos, pairs) counts the worker's items in :attr:`workers`."""
        ray, pending, jobs = self.ray, {}, iter(jobs)
        try:
            while True:
                while len(pending) < self.in_flight:
                    job = next(jobs, None)
                    if job is None:
                        break
                    pending[job[1]()] = job[0]
                if not pending:
                    return
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                job = pending.pop(ref)
                result = self._get(ref, job)
                if result["pycolmap"] != self.pycolmap:
                    raise InputError(f"Ray worker {result['worker']} runs pycolmap {result['pycolmap']}, this machine "
                                     f"{self.pycolmap}: their features and matches could differ",
                                     fix="install the same mvsrecon and pycolmap versions on every node")
                self.workers.setdefault(result["worker"], collections.Counter())[what] += _count(job)
                yield job, result
        finally:
            for ref in pending:  # an error or Ctrl-C: nothing keeps running on the cluster
                ray.cancel(ref, force=True)

    def _get(self, ref: Any, job: Any) -> dict:
        ray = self.ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:  # an exception inside the task: the same on every try
            cause = str(e.cause if getattr(e, "cause", None) is not None else e).strip().splitlines()
            raise SfMError(f"a Ray worker failed on {_describe(job)}: {cause[-1] if cause else type(e).__name__}",
                           fix="the workers' logs (`ray logs`) say more; every node needs the same mvsrecon "
                               "version; rerun the same command to resume") from None
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError,
                ray.exceptions.RayActorError, ray.exceptions.TaskUnschedulableError) as e:
            raise SfMError(f"the Ray workers of {_describe(job)} died on each of {TASK_RETRIES + 1} tries "
                           f"({type(e).__name__}); a worker running out of memory is the usual cause",
                           fix="rerun the same command to resume: what was written stays") from None


def _count(job: Any) -> int:
    return len(job) if isinstance(job, list) else 1


def _describe(job: Any) -> str:
    if isinstance(job, list):
        return f"{len(job)} image pair(s): " + ", ".join(f"{a}-{b}" for a, b in job[:4]) + (" ..." if len(job) > 4 else "")
    return f"photo {job}"


def extract_on_cluster(database: str | Path, images: ImageSet, conf: SfMConfig) -> dict:
    """The features of the photos of ``images`` that ``database`` (imported) lacks, extracted on
    the Ray cluster of ``conf.ray_address``; returns {"extracted": photos, "workers": {id: counts}}."""
    todo = without_features(database, images.names)
    if not todo:
        return {"extracted": 0, "workers": {}}
    with joined(conf.ray_address) as ray:
        driver = _Driver(ray)
        task = driver.remote(extract_photo)
        base = ray.put(skeleton(database))

        def job(name: str) -> tuple[str, Callable[[], Any]]:
            # the photo's bytes are read and put when its task is submitted, dropped when it is done
            return name, lambda: task.remote(base, name, ray.put((images.folder / name).read_bytes()), conf)

        con = _connect(database)
        try:
            with contextlib.closing(driver.results(map(job, todo), "photos")) as results:
                for _, result in results:
                    # no rows: COLMAP could not use the photo (it logs why); locally it is skipped too
                    con.execute("BEGIN")
                    insert_rows(con, result["rows"], replace=False)  # COLMAP keeps a photo's existing rows
                    con.execute("COMMIT")
        finally:
            con.close()
    return {"extracted": len(todo), "workers": {w: dict(c) for w, c in driver.workers.items()}}


def pair_batches(pairs: Sequence[tuple[str, str]], ids: dict[str, int], block: int = BLOCK) -> list[list[tuple[str, str]]]:
    """``pairs`` grouped by the blocks of ``block`` consecutive image ids their photos lie in (pairs
    of the same two blocks together, in their order), each group cut into batches of ``block**2``."""
    groups: dict[tuple[int, int], list[tuple[str, str]]] = {}
    for a, b in pairs:
        key = tuple(sorted(((ids[a] - 1) // block, (ids[b] - 1) // block)))
        groups.setdefault(key, []).append((a, b))
    size = block * block
    return [group[k:k + size] for _, group in sorted(groups.items()) for k in range(0, len(group), size)]


def match_on_cluster(database: str | Path, conf: SfMConfig, pairs: Sequence[tuple[str, str]]) -> dict:
    """Match and verify the ``pairs`` that ``database`` has not matched, on the Ray cluster of
    ``conf.ray_address``; returns {"matched_pairs": pairs, "workers": {id: counts}}."""
    todo = unmatched(database, pairs)
    if not todo:
        return {"matched_pairs": 0, "workers": {}}
    ids = image_ids(database)
    batches = pair_batches(todo, ids)
    uses = collections.Counter(n for batch in batches for n in {n for pair in batch for n in pair})
    with joined(conf.ray_address) as ray:
        driver = _Driver(ray)
        task = driver.remote(match_pairs)
        base = ray.put(skeleton(database))
        con = _connect(database)
        refs: dict[str, Any] = {}  # photo -> its feature rows in the object store, while a batch needs them

        def features(name: str) -> Any:
            if name not in refs:
                refs[name] = ray.put({t: read_rows(con, t, "WHERE image_id = ?", (ids[name],)) for t in FEATURE_TABLES})
            return refs[name]

        def job(batch: list[tuple[str, str]]) -> tuple[list, Callable[[], Any]]:
            names = sorted({n for pair in batch for n in pair})
            return batch, lambda: task.remote(base, batch, conf, *map(features, names))

        try:
            with contextlib.closing(driver.results(map(job, batches), "pairs")) as results:
                for batch, result in results:
                    pair_ids = [(_pair_id(ids[a], ids[b]),) for a, b in batch]
                    con.execute("BEGIN")
                    for table in MATCH_TABLES:  # as COLMAP: a pair with only one of the two is matched anew
                        con.executemany(f"DELETE FROM {table} WHERE pair_id = ?", pair_ids)
                    insert_rows(con, result["rows"], replace=True)
                    con.execute("COMMIT")
                    for name in {n for pair in batch for n in pair}:
                        uses[name] -= 1
                        if uses[name] == 0:
                            refs.pop(name, None)  # the object store frees the rows once no ref holds them
        finally:
            con.close()
    return {"matched_pairs": len(todo), "workers": {w: dict(c) for w, c in driver.workers.items()}}
