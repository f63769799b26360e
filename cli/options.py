"""Command-line options made from the config dataclasses, so no default or help is written twice.

Each field of a config becomes one option: the flag is the field's name (``num_src`` ->
``--num-src``, or ``metadata["flag"]`` where users know another spelling), the help is the
field's docstring and the default is the field's default. A field of the same name in several
configs of one command is one concept and so one option, set in all of them.
"""
from __future__ import annotations

import dataclasses
import functools
import inspect
import sys
import types
import typing
from typing import Any, Callable, Optional

import typer

from mvsrecon.config import field_docs


def flag_of(f: dataclasses.Field) -> str:
    """The long flag of a config field, without its leading dashes."""
    return f.metadata.get("flag", f.name).replace("_", "-")


def panel_of(cls: type) -> str:
    """The help panel of a config's options: ``SfMConfig`` -> "SfM options"."""
    return CLASS_PANELS.get(cls.__name__, cls.__name__.removesuffix("Config").removesuffix("Options") + " options")


RUN_PANEL = "Run options"
PANELS = {"threads": RUN_PANEL}
"""The help panel of a concept that several configs share (one panel wherever it appears)."""
CLASS_PANELS = {"InferOptions": RUN_PANEL}
"""Panels named otherwise than after their config: how the stages run (device, threads, ...)."""
OVERWRITE_HELP = ("Replace what was made with other options instead of stopping with an error (what the same "
                  "options made is reused).")
"""The help of every command's --overwrite."""
THREADS_HELP = "CPU threads, at most the CPUs this machine has (default: all of them)."
"""The help of --threads where no config field gives it (the fields' docstrings say the same)."""


def choices_of(cls: type, f: dataclasses.Field) -> tuple[str, ...] | None:
    """The names a text field takes: ``metadata["choices"]``, or the tuple of strings named after
    the field in its config's module (``matcher`` -> ``MATCHERS``), so a choice added there shows
    in ``--help`` without more code; None for free text."""
    found = f.metadata.get("choices", getattr(sys.modules[cls.__module__], f.name.upper() + "S", None))
    return tuple(found) if isinstance(found, (tuple, list)) and found and all(isinstance(c, str) for c in found) else None


def metavar(choices: tuple[str, ...] | list[str]) -> str:
    """How ``--help`` shows a choice of names: ``[exhaustive|sequential]``."""
    return "[" + "|".join(choices) + "]"


def metavar_of(cls: type, f: dataclasses.Field, hint: Any) -> str | None:
    """The type column of a field's option: its choices, or ``LOW HIGH`` for a pair (typer's own
    ``<FLOAT FLOAT>...`` reads as a repeatable option); None: typer's (INTEGER, TEXT, ...)."""
    if "metavar" in f.metadata:
        return f.metadata["metavar"]
    choices = choices_of(cls, f)
    if choices:
        return metavar(choices)
    if typing.get_origin(hint) is tuple and len(typing.get_args(hint)) == 2:
        return "LOW HIGH"
    return None


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return ...


def _cli_type(hint: Any) -> Any:
    """The type typer parses for a field annotation (``X | None`` -> ``Optional[X]``)."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return Optional[args[0]] if len(args) == 1 else str
    if typing.get_origin(hint) is tuple:
        return typing.Tuple[typing.get_args(hint)]  # noqa: UP006 - typer needs typing.Tuple
    return hint


def config_parameters(*configs: type, exclude: tuple[str, ...] = ()) -> list[inspect.Parameter]:
    """One keyword parameter with a ``typer.Option`` per field of ``configs`` (the first config's
    field, help and panel where names repeat)."""
    fields: dict[str, tuple[type, dataclasses.Field, Any, str, str]] = {}
    for cls in configs:
        hints, docs = typing.get_type_hints(cls), field_docs(cls)
        for f in dataclasses.fields(cls):
            if f.name not in exclude and f.init:
                fields.setdefault(f.name, (cls, f, hints[f.name], docs.get(f.name, ""), panel_of(cls)))
    params = []
    for name, (cls, f, hint, doc, panel) in fields.items():
        default, flag = _default(f), flag_of(f)
        decls = [f"--{flag}/--no-{flag}"] if hint is bool and default else [f"--{flag}"]
        option = typer.Option(default, *decls, help=doc, show_default=default not in (None, "", ...),
                              rich_help_panel=PANELS.get(name, panel), metavar=metavar_of(cls, f, hint))
        params.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=_cli_type(hint)))
    return params


def with_config_options(*configs: type, exclude: tuple[str, ...] = ()) -> Callable[[Callable], Callable]:
    """Decorate a command whose ``**values`` receive the options of ``configs`` (see :func:`build`)."""

    def decorate(fn: Callable) -> Callable:
        own = [p for p in inspect.signature(fn, eval_str=True).parameters.values()
               if p.kind is not inspect.Parameter.VAR_KEYWORD]
        taken = {p.name for p in own}
        extra = [p for p in config_parameters(*configs, exclude=exclude) if p.name not in taken]

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            return fn(**kwargs)

        del command.__wrapped__  # typer must see the new signature, not fn's
        command.__signature__ = inspect.Signature(own + extra)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in own + extra}
        return command

    return decorate


def build(cls: type, values: dict[str, Any]) -> Any:
    """An instance of config ``cls`` from a command's option ``values`` (its fields only)."""
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    kwargs = {k: v for k, v in values.items() if k in names}
    for k, v in kwargs.items():
        if isinstance(v, list):  # typer gives tuples of nargs options as lists in some versions
            kwargs[k] = tuple(v)
    return cls(**kwargs)


def unasked(*names: str) -> set[str]:
    """The flags (``--num-src``) of the options ``names`` (``num_src``) that the running command
    was not given, so that a note about a default's effect is left out where nobody chose it."""
    import click

    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return set()
    given = {n for n in names if ctx.get_parameter_source(n) not in (None, click.core.ParameterSource.DEFAULT,
                                                                      click.core.ParameterSource.DEFAULT_MAP)}
    return {"--" + n.replace("_", "-") for n in names if n not in given}


def about_unasked(text: str, flags: set[str]) -> bool:
    """Whether the message ``text`` is a note on one of ``flags`` ("--num-src 10: ...")."""
    return text.split(" ", 1)[0].rstrip(":") in flags

