"""The typer app object, the shared console and the error handling of every command.

Command modules (``cli/cmd_*.py``) import ``app`` from here and register their commands;
``cli/main.py`` imports them all.
"""
from __future__ import annotations

import errno
import sys
import traceback

import typer
import typer.core
from rich.console import Console

from mvsrecon import __version__
from mvsrecon.errors import MvsreconError

COMMAND_ORDER = ("run", "sfm", "prepare", "infer", "fuse", "mesh", "eval", "preview", "weights", "train", "synthetic")


class _Commands(typer.core.TyperGroup):
    """Lists commands in the order a user meets them (typer lists groups such as eval last)."""

    def list_commands(self, ctx):  # noqa: ANN001
        names = super().list_commands(ctx)
        return sorted(names, key=lambda n: COMMAND_ORDER.index(n) if n in COMMAND_ORDER else len(COMMAND_ORDER))


app = typer.Typer(
    cls=_Commands,
    name="mvsrecon",
    help="Turn a folder of photos into a dense coloured 3D point cloud (SfM + MVSFormer + fusion).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)

_state = {"debug": False}
PLANESWEEP_NOTE = ("[dim]depth maps came from the weights-free plane-sweep estimator; for MVSFormer install weights "
                   "with `mvsrecon weights import FILE --variant mvsformer`[/]")
# click's ClickException, found through typer's own re-export, so that it is the class typer raises
# whether typer uses click itself or a vendored copy of it
_CLICK_ERRORS = typer.BadParameter.__mro__[2]
_USER_OS_ERRORS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT}


def _version(value: bool) -> None:
    if value:
        console.print(f"mvsrecon {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks of unexpected errors."),
) -> None:
    """mvsrecon: photos → poses → depth maps → fused point cloud."""
    _state["debug"] = debug


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: run the app, map errors to exit codes.

    mvsrecon errors (caused by the user) print in red with their fix and exit 2; anything
    unexpected exits 1 with a short message (the traceback with ``--debug``).
    """
    args = sys.argv[1:] if argv is None else argv
    _state["debug"] = "--debug" in args
    try:
        rc = app(args=args, standalone_mode=False)
        # without standalone mode click returns (not raises) the exit code of an interrupted command
        if isinstance(rc, int) and rc:
            if rc == 130:
                err_console.print("[red]interrupted[/] (rerun the same command to resume)")
            sys.exit(rc)
    except MvsreconError as e:
        err_console.print(f"[bold red]error:[/] [red]{e.message}[/]", highlight=False)
        if e.path is not None:
            err_console.print(f"  [red]path:[/] {e.path}", highlight=False)
        if e.fix:
            err_console.print(f"  [yellow]fix:[/] {e.fix}", highlight=False)
        sys.exit(2)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except (typer.Abort, KeyboardInterrupt):  # click turns Ctrl-C into Abort
        err_console.print("[red]interrupted[/] (rerun the same command to resume)")
        sys.exit(130)
    except _CLICK_ERRORS as e:  # a usage error: the usage line, the error and "try --help"
        e.show()
        sys.exit(2)
    except Exception as e:  # noqa: BLE001 - the top-level safety net
        if isinstance(e, OSError) and e.errno in _USER_OS_ERRORS:  # a full or read-only disk
            err_console.print(f"[bold red]error:[/] [red]{e.strerror}[/]", highlight=False)
            if e.filename:
                err_console.print(f"  [red]path:[/] {e.filename}", highlight=False)
            err_console.print("  [yellow]fix:[/] free disk space or choose a writable output folder", highlight=False)
            sys.exit(2)
        if _state["debug"]:
            traceback.print_exc()
        err_console.print(f"[bold red]unexpected error:[/] {type(e).__name__}: {e}", highlight=False)
        if not _state["debug"]:
            err_console.print("rerun with --debug for the traceback, and please report it")
        sys.exit(1)
