"""Every option of a command checked before its first stage starts: each config's own
``validate()``, the paths, and the run options; the first bad one is an InputError that names
its flag. Nothing here writes, torch is loaded only to check a ``--device`` other than auto
or cpu or an MVSFormer ``--estimator``, and the network is touched only to see that something
answers at ``--ray-address``, so the command line can call these before it loads the stages: a
bad option fails in a fraction of a second. Options come before paths: what is checked first
never depends on the folders given.
"""
from __future__ import annotations

from pathlib import Path

from ..depth.config import DepthConfig
from ..errors import InputError, WeightsError
from ..fusion.config import FusionConfig
from ..scene.prepare import PrepareConfig
from ..sfm.config import SfMConfig
from ..utils.ray_cluster import check_cluster
from .options import InferOptions, RunConfig, check_device, check_threads

UNTIL = ("sfm", "infer", "fuse")
"""The stages ``run --until`` can stop after."""


def _nearest_existing(path: Path) -> Path:
    for p in (path, *path.parents):
        if p.exists():
            return p
    return path


def check_output_folder(out: str | Path, what: str = "the output folder") -> None:
    """InputError when ``out`` (created later if missing) is a file or lies under a file."""
    out = Path(out)
    found = _nearest_existing(out)
    if not found.is_dir():
        raise InputError(f"{what} is a file" if found == out else f"{what} would lie inside a file", found,
                         "choose a folder (it is created if missing), not a file")


def check_output_file(out: str | Path, flag: str = "--out") -> None:
    """InputError naming ``flag`` when the cloud path ``out`` is a folder, lies under a file, or
    is not a .ply file."""
    out = Path(out)
    if out.is_dir():
        raise InputError(f"{flag} is a folder; fusion writes one .ply file", out, "pass a path such as OUT/fused.ply")
    if out.suffix.lower() != ".ply":
        raise InputError(f"{flag} must name a .ply file", out, f"pass a path such as {out.with_suffix('.ply')}")
    check_output_folder(out.parent, f"the folder of {flag}")


def check_images_folder(images: str | Path, out: str | Path) -> None:
    """InputError when ``images`` is missing or holds no photo, or ``out`` is it or inside it."""
    from ..io.images import list_images

    images, out = Path(images), Path(out)
    list_images(images)
    if out.resolve() == images.resolve() or images.resolve() in out.resolve().parents:
        raise InputError("the output folder must not be the photo folder or inside it", out,
                         "choose an output folder outside the photos")


def check_estimator(conf: DepthConfig, options: InferOptions) -> None:
    """WeightsError naming --estimator when an MVSFormer variant is asked for by name and neither
    ``--weights`` nor installed weights are there (``auto`` falls back to the plane sweep)."""
    name = conf.estimator.lower()
    if name in ("auto", "planesweep") or options.weights:
        return
    from ..model.weights import installed_weights, weights_dir

    if installed_weights(name) is None:
        raise WeightsError(f"--estimator {name}: no {name} weights are installed", weights_dir(),
                           f"run `mvsrecon weights import FILE --variant {name}`, pass --weights FILE, "
                           "or use --estimator planesweep")


def check_depth(conf: DepthConfig, prepare: PrepareConfig, options: InferOptions) -> None:
    """The options of scene preparation and the depth stage, and how it runs."""
    conf.validate()
    prepare.validate()
    options.validate()
    check_estimator(conf, options)
    check_cluster(options.executor, options.ray_address)


def check_sfm(conf: SfMConfig, images: str | Path, out: str | Path, prepare: PrepareConfig | None = None) -> None:
    """``mvsrecon sfm``: the photos, the output folder, the SfM (and preparation) options."""
    conf.validate()
    check_cluster(conf.executor, conf.ray_address)
    if prepare is not None:
        prepare.validate()
    check_output_folder(out)
    check_images_folder(images, out)


def check_prepare(conf: PrepareConfig, workspace: str | Path, out: str | Path) -> None:
    """``mvsrecon prepare``: the workspace is one the importer reads, OUT is no file, the options."""
    from ..scene.importer import find_workspace

    conf.validate()
    find_workspace(workspace)
    check_output_folder(out)


def check_infer(conf: DepthConfig, workspace: str | Path, out: str | Path | None, prepare: PrepareConfig,
                options: InferOptions) -> None:
    """``mvsrecon infer``: the options, the workspace is one the importer reads, ``--out`` is no file."""
    from ..scene.importer import find_workspace

    check_depth(conf, prepare, options)
    find_workspace(workspace)
    if out is not None:
        check_output_folder(out, "--out")


def check_fuse(conf: FusionConfig, workspace: str | Path, out: str | Path | None, options: InferOptions) -> None:
    """``mvsrecon fuse``: the options, the workspace is a depth workspace, ``--out`` (None: the
    default inside the workspace) a .ply path."""
    from ..depth.workspace import load

    conf.validate()
    check_device(options.device)
    check_threads(options.threads)
    scene = load(workspace)
    most = max((len(v.sources) for v in scene.views), default=0)
    if conf.min_views > most:
        raise InputError(f"--min-views {conf.min_views}: no view of this workspace ranks more than {most} source "
                         f"views, so no pixel could have {conf.min_views} agreeing sources", workspace,
                         f"use --min-views {max(1, most)} or less (1 or 2 is usual)")
    if out is not None:
        check_output_file(out)


def check_run(conf: RunConfig, images: str | Path, out: str | Path, until: str, options: InferOptions) -> None:
    """``mvsrecon run``: every option of every stage, whatever ``until`` says."""
    if until not in UNTIL:
        raise InputError(f"unknown --until '{until}'", fix=f"use one of: {', '.join(UNTIL)}")
    check_depth(conf.depth, conf.prepare, options)
    conf.fusion.validate()
    if conf.prepare.min_points > conf.sfm.max_num_features:
        raise InputError(f"--min-points {conf.prepare.min_points} is more than the --max-num-features "
                         f"{conf.sfm.max_num_features} a view can observe, so no view would have a depth range",
                         fix="the default --min-points is 20")
    check_sfm(conf.sfm, images, out)
