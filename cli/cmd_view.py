"""`mvsrecon view PATH`: the reconstruction in the browser; and `--view` of run and infer (:func:`live_view`)."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import typer

from viewer.config import ViewerConfig, ViewerOptions

from .app import app, console, err_console, say_on_stop
from .options import build, with_config_options

SSH = "from another machine: ssh -L {port}:localhost:{port} USER@HOST, then open http://localhost:{port}"


@app.command("view")
@with_config_options(ViewerConfig)
def view_cmd(
    path: Path = typer.Argument(..., metavar="PATH",
                                help="A run folder, a depth workspace, a .ply cloud or mesh, or a COLMAP sparse model."),
    **values,
) -> None:
    """Look at a reconstruction in the browser: the cloud, the cameras with their photos, depth maps.

    Serves on 127.0.0.1 (this machine only) and prints the URL; Ctrl-C stops it.

    On a remote machine, forward the port over SSH: ssh -L 8080:localhost:8080 USER@HOST, then open http://localhost:8080.

    Needs the viser package: pip install 'mvsrecon\\[view]'.
    """
    conf = build(ViewerConfig, values)
    conf.validate()
    from viewer.content import find_content
    from viewer.server import Viewer

    content = find_content(path)
    viewer = Viewer(conf, title=f"mvsrecon: {path.name}")
    try:
        viewer.show(content)
        console.print(f"viewer of {path} ({content.kind}): [bold]{viewer.url}[/]", highlight=False, soft_wrap=True)
        if viewer.cloud is not None:
            console.print(f"cloud: {viewer.cloud.kept}", highlight=False)
        _say_how_to_reach(viewer)
        console.print("Ctrl-C stops it", highlight=False)
        while True:
            time.sleep(3600)
    finally:
        viewer.close()


def _say_how_to_reach(viewer: Any) -> None:
    if viewer.conf.host in ("127.0.0.1", "localhost", "::1"):
        console.print(SSH.format(port=viewer.port), highlight=False, soft_wrap=True, style="dim")


class _NoView:
    """What :func:`live_view` gives without ``--view``: the command's own progress, nothing served."""

    def feed(self, progress: Any) -> Any:
        return progress

    def serve_until_stopped(self) -> None:
        pass

    def __enter__(self) -> "_NoView":
        return self

    def __exit__(self, *exc: Any) -> None:
        pass


class _LiveView(_NoView):
    def __init__(self, conf: ViewerOptions, folder: Path, also: tuple[Path, ...]):
        from viewer.live import LiveFeed
        from viewer.server import Viewer

        self.viewer = Viewer(conf, title=f"mvsrecon: {folder.name}")
        try:
            self.live = LiveFeed(self.viewer, folder, also)
        except BaseException:
            self.viewer.close()
            raise
        err_console.print(f"viewer: [bold]{self.viewer.url}[/] (Ctrl-C stops the command and the viewer)",
                          highlight=False, soft_wrap=True)
        if conf.host in ("127.0.0.1", "localhost", "::1"):
            err_console.print(SSH.format(port=self.viewer.port), highlight=False, soft_wrap=True, style="dim")

    def feed(self, progress: Any) -> Any:
        """``progress`` and the viewer, both given every event."""
        def both(ev: Any) -> None:
            self.live(ev)
            progress(ev)

        return both

    def serve_until_stopped(self) -> None:
        """After the command: keep serving its result until Ctrl-C."""
        try:
            self.live.close()
            say_on_stop("the command had finished; the viewer stopped")
            err_console.print(f"finished; the viewer stays open at [bold]{self.viewer.url}[/] until Ctrl-C",
                              highlight=False, soft_wrap=True)
            while True:
                time.sleep(3600)
        finally:
            self.viewer.close()

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is not None:  # the command failed or was stopped: so is the viewer
            self.live.close(timeout=1.0)
            self.viewer.close()


def live_view(values: dict[str, Any], folder: Path, also: tuple[Path, ...] = ()) -> _NoView:
    """The ``--view`` of a command writing ``folder`` (from the command's option ``values``): use it
    as a context manager around the work, pass ``feed(progress)`` as its progress callback, and call
    ``serve_until_stopped()`` when the command's own output is printed. Without ``--view`` it does nothing."""
    conf = build(ViewerOptions, values)
    conf.validate()
    return _LiveView(conf, Path(folder), tuple(Path(p) for p in also)) if conf.view else _NoView()
