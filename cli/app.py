"""The typer app object, the shared console and the error handling of every command.

Command modules (``cli/cmd_*.py``) import ``app`` from here and register their commands;
``cli/main.py`` imports them all.
"""
from __future__ import annotations

import contextlib
import errno
import signal
import sys
import threading
import traceback
from pathlib import Path

import typer
import typer.core
import typer.main
from rich.console import Console
from rich.markup import escape

from mvsrecon import __version__
from mvsrecon.errors import DISK_FULL_ERRNOS, STOP_SIGNALS, DiskFullError, InputError, Interrupted, MvsreconError

COMMAND_ORDER = ("run", "sfm", "prepare", "infer", "fuse", "mesh", "eval", "preview", "view", "weights", "train", "synthetic")


class _Commands(typer.core.TyperGroup):
    """Lists commands in the order a user meets them (typer lists groups such as eval last)."""

    def list_commands(self, ctx):  # noqa: ANN001
        names = super().list_commands(ctx)
        return sorted(names, key=lambda n: COMMAND_ORDER.index(n) if n in COMMAND_ORDER else len(COMMAND_ORDER))


app = typer.Typer(
    cls=_Commands,
    name="mvsrecon",
    help="Turn a folder of photos into a dense coloured 3D point cloud: SfM, then depth maps (MVSFormer, or "
         "without its weights a plane sweep), then fusion.",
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
_UNWRITABLE = {errno.EROFS, errno.EACCES, errno.EPERM}
_INTERRUPTED = {128 + signum for signum in STOP_SIGNALS}
_RESUME = {"train": "continue with `mvsrecon train --out RUN --resume`", "view": "the viewer stopped"}
"""How to resume an interrupted command, where it is not "rerun the same command"."""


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


def say_on_stop(note: str) -> None:
    """What the "interrupted" line says when a signal stops the command from now on, instead of
    the resume advice: a finished run whose viewer stays open has nothing to resume."""
    _state["stop_note"] = note


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: run the app, map its end to an exit code (README, *Exit codes*).

    0 success; 2 an error the user can fix (an mvsrecon error, a full or read-only disk, a usage
    error), printed in red with its fix; 1 a bug, one line (the traceback with ``--debug``);
    128 + signal number when SIGINT, SIGTERM or SIGHUP stopped the command (130, 143, 129).
    """
    args = sys.argv[1:] if argv is None else argv
    _state["debug"] = "--debug" in args
    _state["stop_note"] = None
    stop = _StopSignals()
    try:
        stop.install()
        # click's own main() would turn Ctrl-C into exit code 130 and lose which signal it was:
        # run the command the way it does, minus that
        command = typer.main.get_command(app)
        with command.make_context("mvsrecon", list(args)) as ctx:
            command.invoke(ctx)
        code = 0
    except BaseException as e:  # noqa: BLE001 - every end of a command becomes an exit code here
        stop.disarm()
        code = 0 if stop.signum else _report(e)  # what a signal caused is not reported
    finally:
        stop.restore()
    if stop.signum:  # a signal ends the command however it surfaced
        code = 128 + stop.signum
    if code in _INTERRUPTED:
        name = next((a for a in args if not a.startswith("-")), "")  # global options take no values
        note = _state.get("stop_note") or _RESUME.get(name, "rerun the same command to resume")
        _print(err_console, f"[red]interrupted[/] ({note})")
    if code:
        sys.exit(code)


class _StopSignals:
    """The handler of SIGINT, SIGTERM and SIGHUP while a command runs.

    The first signal raises :class:`Interrupted` in the main thread, so that every command stops
    the way Ctrl-C stops it (temp files removed, child processes killed and reaped). Later ones
    are only ignored, so that the clean-up the first started finishes; so is one that arrives
    once the command has ended (``disarm``), whose number still sets the exit code.
    """

    def __init__(self) -> None:
        self.signum = 0
        self._armed = True
        self._previous: dict[int, object] = {}

    def __call__(self, signum: int, frame: object) -> None:
        if not self.signum:
            self.signum = signum
            if self._armed:
                raise Interrupted(signum)

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():  # handlers can only be set there
            self._previous = {signum: signal.signal(signum, self) for signum in STOP_SIGNALS}

    def disarm(self) -> None:
        self._armed = False

    def restore(self) -> None:
        """Put the handlers back as they were before :meth:`install`."""
        self._armed = False
        for signum, handler in self._previous.items():
            if handler is not None:
                signal.signal(signum, handler)
        self._previous = {}


def _report(e: BaseException) -> int:
    """Print what ended a command with exception ``e``; return the exit code."""
    if isinstance(e, SystemExit):
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    if isinstance(e, typer.Exit):
        return e.exit_code
    if isinstance(e, Interrupted):  # a child process was stopped by a signal
        return 128 + e.signum
    if isinstance(e, (typer.Abort, KeyboardInterrupt, EOFError)):  # Ctrl-C outside our handler, end of input
        return 130
    if isinstance(e, _CLICK_ERRORS):  # a usage error: the usage line, the error and "try --help"
        e.show()
        return 2
    user = _user_error(e)
    if user is not None:
        _print(err_console, f"[bold red]error:[/] [red]{escape(user.message)}[/]")
        if user.path is not None:
            _print(err_console, f"  [red]path:[/] {escape(str(user.path))}")
        if user.fix:
            _print(err_console, f"  [yellow]fix:[/] {escape(user.fix)}")
        return 2
    if _state["debug"]:
        traceback.print_exception(e)
    text = str(e).strip()
    head = f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__
    hint = "" if _state["debug"] else " (rerun with --debug for the traceback)"
    _print(err_console, f"[bold red]unexpected error:[/] {escape(head)} — please report it{hint}")
    return 1


def _user_error(e: BaseException) -> MvsreconError | None:
    """``e`` as an error the user can fix (an mvsrecon error, a full or read-only disk), or None."""
    if isinstance(e, MvsreconError):
        return e
    if isinstance(e, OSError) and e.errno in DISK_FULL_ERRNOS:
        return DiskFullError.at(Path(e.filename).parent if e.filename else None, e.strerror or str(e))
    if isinstance(e, OSError) and e.errno in _UNWRITABLE:
        return InputError(e.strerror or str(e), e.filename,
                          "check the permissions of this path, or choose a writable output folder")
    return None


def _print(console: Console, text: str) -> None:
    """Print one message line unwrapped (paths stay whole for copying; the terminal wraps), and
    nothing when the terminal is gone (after SIGHUP a write to it fails)."""
    with contextlib.suppress(OSError):
        console.print(text, highlight=False, soft_wrap=True)
