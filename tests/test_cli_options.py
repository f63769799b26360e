"""The command line's options are the config fields: same name, default and help, written once."""
from __future__ import annotations

import dataclasses

import pytest
import typer

from cli.main import app
from mvsrecon.config import field_docs
from mvsrecon.depth.config import DepthConfig
from mvsrecon.fusion.config import FusionConfig
from mvsrecon.pipeline.options import InferOptions
from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.sfm.config import SfMConfig
from viewer.config import ViewerConfig, ViewerOptions

COMMANDS = {
    "run": (SfMConfig, PrepareConfig, DepthConfig, FusionConfig, InferOptions, ViewerOptions),
    "sfm": (SfMConfig, PrepareConfig),
    "prepare": (PrepareConfig,),
    "infer": (DepthConfig, PrepareConfig, InferOptions, ViewerOptions),
    "fuse": (FusionConfig, InferOptions),
    "view": (ViewerConfig,),
}
NOT_OPTIONS = {"fuse": {"shard", "weights", "precision", "executor", "ray_address"}}


def _default(f):
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_config_field_is_an_option_with_its_name_default_and_help(command):
    params = {p.name: p for p in typer.main.get_command(app).commands[command].params}
    docs: dict[str, str] = {}  # a field shared by several configs takes the first one's help
    for cls in COMMANDS[command]:
        docs = {**field_docs(cls), **docs}
    for cls in COMMANDS[command]:
        for f in dataclasses.fields(cls):
            if f.name in NOT_OPTIONS.get(command, ()):
                assert f.name not in params
                continue
            p = params.get(f.name)
            assert p is not None, f"{command}: {cls.__name__}.{f.name} has no option"
            flag = "--" + f.metadata.get("flag", f.name).replace("_", "-")
            assert flag in p.opts, (command, f.name, p.opts)
            default = _default(f)
            assert p.default == default, (command, f.name)
            assert p.help == docs[f.name] and docs[f.name], (command, f.name, p.help)


def test_a_field_shared_by_configs_has_one_default():
    """One option sets a field of that name in every config of a command, so the defaults must agree."""
    for command, configs in COMMANDS.items():
        seen = {}
        for cls in configs:
            for f in dataclasses.fields(cls):
                if f.name in seen:
                    assert _default(f) == seen[f.name], (command, cls.__name__, f.name)
                seen.setdefault(f.name, _default(f))


def test_flags_take_no_value_and_usage_names_the_arguments():
    group = typer.main.get_command(app)
    run = group.commands["run"]
    overwrite = next(p for p in run.params if p.name == "overwrite")
    assert overwrite.is_flag and overwrite.opts == ["--overwrite"]
    ctx = run.make_context("run", ["IMG", "OUT"])
    assert run.collect_usage_pieces(ctx) == ["[OPTIONS]", "IMAGES", "OUT"]
    assert list(group.list_commands(ctx)) == ["run", "sfm", "prepare", "infer", "fuse", "mesh", "eval", "preview",
                                             "view", "weights", "train", "synthetic"]
