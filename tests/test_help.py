"""`--help` says each thing once and in the user's words: arguments with their help, choices as
the type, one description and one panel per concept, no Python words."""
from __future__ import annotations

import re

import click
import pytest
import typer
from typer.testing import CliRunner

import cli.main  # noqa: F401 - registers the commands
from cli.app import app
from cli.options import OVERWRITE_HELP, metavar

GROUP = typer.main.get_command(app)


def commands(group: click.Group = GROUP, prefix: str = ""):
    for name, command in group.commands.items():
        if isinstance(command, click.Group):
            yield from commands(command, f"{prefix}{name} ")
        else:
            yield f"{prefix}{name}", command


COMMANDS = dict(commands())


def help_text(name: str, rich: bool = True) -> str:
    import typer.core

    old, typer.core.HAS_RICH = typer.core.HAS_RICH, rich
    try:
        r = CliRunner().invoke(app, [*name.split(), "--help"], env={"COLUMNS": "200"}, terminal_width=200)
    finally:
        typer.core.HAS_RICH = old
    assert r.exit_code == 0, r.output
    return " ".join(r.output.replace("│", " ").split())


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_argument_has_help_and_help_shows_it(name):
    arguments = [p for p in COMMANDS[name].params if isinstance(p, click.Argument)]
    for rich in (True, False):
        text = help_text(name, rich)
        for p in arguments:
            assert p.help and " ".join(p.help.split()[:4]) in text, (name, p.name, rich)


def test_fixed_choices_show_as_the_type():
    from mvsrecon.depth.config import ESTIMATORS
    from mvsrecon.fusion.config import METHODS
    from mvsrecon.pipeline.checks import UNTIL
    from mvsrecon.pipeline.options import DEVICES, EXECUTORS, PRECISIONS
    from mvsrecon.sfm.config import MAPPERS, MATCHERS

    want = {"matcher": MATCHERS, "mapper": MAPPERS, "estimator": ESTIMATORS, "method": METHODS, "until": UNTIL,
            "device": DEVICES, "precision": PRECISIONS, "executor": EXECUTORS}
    seen = set()
    for name, command in COMMANDS.items():
        for p in command.params:
            if p.name in want:
                assert p.metavar == metavar(want[p.name]), (name, p.name, p.metavar)
                seen.add(p.name)
    assert seen == set(want)
    from mvsrecon.sfm.config import MATCHERS

    assert "[" + "|".join(MATCHERS[:2]) in help_text("sfm")  # the tuple in sfm/config.py, whatever it holds


def test_the_copies_of_choices_the_cli_keeps_to_start_fast_are_the_real_ones():
    from cli import cmd_synthetic, cmd_train, cmd_weights
    from mvsrecon.model.variants import VARIANTS
    from mvsrecon.synthetic.scene import KINDS
    from mvsrecon.train.config import AMP_MODES

    assert cmd_synthetic.KINDS == KINDS and cmd_train.AMP_MODES == AMP_MODES
    assert cmd_weights.VARIANTS == tuple(VARIANTS)


def test_a_pair_reads_as_one_pair():
    text = help_text("prepare")
    assert "--depth-percentiles LOW HIGH" in text and "FLOAT FLOAT>..." not in text


def test_one_description_and_one_panel_per_concept():
    helps, panels = {}, {}
    for name, command in COMMANDS.items():
        for p in command.params:
            if isinstance(p, click.Option) and p.name in ("num_src", "threads", "device", "overwrite", "seed"):
                helps.setdefault(p.name, {}).setdefault(p.help, []).append(name)
                panels.setdefault(p.name, {}).setdefault(getattr(p, "rich_help_panel", None), []).append(name)
    for concept in ("num_src", "threads", "overwrite"):
        assert len(helps[concept]) == 1, helps[concept]
    assert len(panels["threads"]) == 1 and len(panels["num_src"]) >= 1, panels["threads"]
    assert list(helps["overwrite"]) == [OVERWRITE_HELP]


def test_no_python_words_in_help():
    for name, command in COMMANDS.items():
        for p in command.params:
            text = getattr(p, "help", None) or ""
            found = re.findall(r"\b(?:None|True|False)\b|``|\b[a-z]+_[a-z_]+\b", text)
            assert not found, (name, p.name, found, text)
    assert "plane sweep" in help_text("") or "plane sweep" in GROUP.help


def test_eval_points_min_views_help_says_what_its_default_counts():
    p = next(p for p in COMMANDS["eval points"].params if p.name == "min_views")
    assert p.default == 1 and "1 all that any camera sees" in p.help and "2 only what MVS can triangulate" in p.help
