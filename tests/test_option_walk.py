"""Every numeric option of every command, walked with negative, zero, absurdly large and
non-finite values: the command exits 2 (an error the user can fix) or 0, never 1 (a bug) or a
signal, and a value the option's range does not allow is refused naming the flag before any
work. The inputs are missing or empty, so a value the checks accept ends at the input check
(exit 2) instead of starting real work: each case is one in-process call of a few milliseconds.
"""
from __future__ import annotations

import math

import click
import pytest
import typer

import cli.main  # noqa: F401 - registers the commands
from cli.app import app, main

INTS = (-5, 0, 999_999_999, 2**40)
FLOATS = (-5.0, 0.0, 1e30, math.inf, math.nan)

ACCEPTED = {
    # (command, flag): values the option takes, each for a reason
    ("run", "--max-image-size"): {999_999_999}, ("sfm", "--max-image-size"): {999_999_999},  # a cap above any photo
    ("run", "--undistort-max-image-size"): {999_999_999}, ("sfm", "--undistort-max-image-size"): {999_999_999},
    ("run", "--max-size"): {999_999_999}, ("infer", "--max-size"): {999_999_999},
    ("run", "--seed"): {0, 999_999_999}, ("sfm", "--seed"): {0, 999_999_999},  # a seed fits pycolmap's int
    ("eval points", "--seed"): {0, 999_999_999}, ("synthetic", "--seed"): {0, 999_999_999},
    ("run", "--conf"): {0.0}, ("fuse", "--conf"): {0.0},  # keep every confidence
    ("run", "--depth-margin"): {0.0}, ("sfm", "--depth-margin"): {0.0}, ("prepare", "--depth-margin"): {0.0},
    ("infer", "--depth-margin"): {0.0},
    ("run", "--theta0"): {0.0}, ("sfm", "--theta0"): {0.0}, ("prepare", "--theta0"): {0.0},
    ("infer", "--theta0"): {0.0},
    ("run", "--max-spread"): {0.0}, ("fuse", "--max-spread"): {0.0},  # read the nearest pixel only
    ("mesh", "--trim"): {0.0},  # trim nothing
    ("train", "--workers"): {0},  # load in the main process
    ("train", "--stop-at-step"): {999_999_999},  # a session ends at the recipe's last step anyway
    # checked against the ground truth's cameras once it is loaded, before any distance is computed
    ("eval points", "--min-views"): {999_999_999, 2**40},
    # the viewer: port 0 asks the system for a free port; a point budget above the cloud sends it whole
    **{(c, "--port"): {0} for c in ("view", "run", "infer")},
    **{(c, "--max-points"): {999_999_999, 2**40} for c in ("view", "run", "infer")},
}


def _commands(group: click.Group, prefix: str = ""):
    for name, command in group.commands.items():
        if isinstance(command, click.Group):
            yield from _commands(command, f"{prefix}{name} ")
        else:
            yield f"{prefix}{name}", command


def _numeric(param: click.Parameter):
    """The values to walk for ``param``, or None for a parameter that takes no number."""
    if not isinstance(param, click.Option) or param.is_flag:
        return None
    types = param.type.types if isinstance(param.type, click.Tuple) else [param.type]
    if all(isinstance(t, click.types.IntParamType) for t in types):
        values = INTS
    elif all(isinstance(t, (click.types.FloatParamType, click.types.IntParamType)) for t in types):
        values = FLOATS
    else:
        return None
    return [tuple(v for _ in types) if param.nargs > 1 else v for v in values]


CASES = [(name, param.opts[0], value) for name, command in _commands(typer.main.get_command(app))
         for param in command.params if (values := _numeric(param)) for value in values]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, list[str]]:
    """Each command's positional arguments: an empty folder, a missing file or a path under a file."""
    root = tmp_path_factory.mktemp("walk")
    empty, afile = root / "empty", root / "afile"
    empty.mkdir()
    afile.write_text("not a folder")
    missing = str(root / "missing.ply")
    return {"run": [str(empty), str(root / "out")], "sfm": [str(empty), str(root / "out")],
            "prepare": [str(empty)], "infer": [str(empty)], "fuse": [str(empty)], "mesh": [missing],
            "eval points": [missing, str(root / "missing-gt")], "preview": [missing, str(root / "p.png")],
            "train": ["--out", str(afile / "run")], "synthetic": [str(afile)], "view": [missing]}


def test_the_walk_covers_every_command_with_numbers():
    assert {c for c, _, _ in CASES} == {"run", "sfm", "prepare", "infer", "fuse", "mesh", "eval points", "preview",
                                        "train", "synthetic", "view"}
    assert len(CASES) > 300


def _text(value) -> list[str]:
    return [repr(v) if isinstance(v, float) and math.isfinite(v) else str(v) for v in
            (value if isinstance(value, tuple) else (value,))]


@pytest.mark.parametrize("command, flag, value", CASES, ids=[f"{c}{f}={v}" for c, f, v in CASES])
def test_every_numeric_value_exits_2_or_0_and_a_refused_one_names_its_flag(command, flag, value, inputs, capsys):
    args = [*command.split(), *inputs[command], flag, *_text(value)]
    with pytest.raises(SystemExit) as e:
        main(args)
    err = " ".join(capsys.readouterr().err.split())
    assert e.value.code in (0, 2), (args, e.value.code, err)
    assert "unexpected error" not in err, (args, err)
    accepted = ACCEPTED.get((command, flag), set())
    if not (value in accepted or (isinstance(value, float) and value == 0.0 and 0.0 in accepted)):
        assert flag in err, f"{' '.join(args)}: accepted, then {err!r}"


def test_the_accepted_values_are_options_of_these_commands():
    """The table above names no option that does not exist (a renamed flag would hide there)."""
    known = {(c, f) for c, f, _ in CASES}
    assert set(ACCEPTED) <= known, set(ACCEPTED) - known
