"""The viewer's options: where it serves and how many cloud points it sends to the browser."""
from __future__ import annotations

from dataclasses import dataclass

from mvsrecon.errors import InputError


@dataclass
class ViewerConfig:
    """Options of ``mvsrecon view`` (and of ``--view`` on run and infer)."""

    host: str = "127.0.0.1"
    """Address to serve on: 127.0.0.1 serves this machine only (from another machine forward the port
    over SSH: ssh -L 8080:localhost:8080 USER@HOST, then open http://localhost:8080); 0.0.0.0 serves
    every network interface."""
    port: int = 8080
    """Port to serve on (the next free one when it is taken; 0: any free port)."""
    max_points: int = 500_000
    """Most cloud points sent to the browser (a budget it draws smoothly and receives in a second over
    SSH); a larger cloud is subsampled evenly, every k-th point, and the viewer says what it kept."""

    def validate(self) -> None:
        """Raise InputError, naming the flag, for values no viewer can use."""
        if not self.host.strip():
            raise InputError("--host must be an address such as 127.0.0.1 or 0.0.0.0 (got an empty one)")
        if not 0 <= self.port <= 65535:
            raise InputError(f"--port must be in 0..65535 (0: any free port), got {self.port}")
        if self.max_points < 1:
            raise InputError(f"--max-points must be at least 1, got {self.max_points}")


@dataclass
class ViewerOptions(ViewerConfig):
    """``--view`` of run and infer, and where that viewer serves."""

    view: bool = False
    """Serve the viewer while the command works (cameras after SfM, each depth map as it is written,
    the cloud after fusion, progress and stage summaries) and, once it has finished, until Ctrl-C."""
