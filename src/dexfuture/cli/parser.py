"""argparse generated from the command configs (``configs.py``): one subcommand per config, one flag per field."""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

from dexfuture.cli.configs import Command, flag_name

GROUP_HELP = {"demos": "procedural demonstrations", "data": "datasets from recordings (OakInk2, rollouts)",
              "train": "training", "eval": "evaluation"}  # fmt: skip


class UsageError(ValueError):
    """A flag argparse rejected (unknown, missing, not a number, not a choice)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> typing.NoReturn:
        # main() prints it as one line and returns 2, like every other bad input
        raise UsageError(f"{message} (see `{self.prog} --help`)")


def _help_text(f: dataclasses.Field, required: bool) -> str:
    notes = []
    if not required and f.default is not None and f.default is not False:
        notes.append(f"default: {f.default}")
    return (f.metadata["help"] + (f" ({'; '.join(notes)})" if notes else "")).replace("%", "%%")


def _add_flag(parser: argparse.ArgumentParser, f: dataclasses.Field, hint: Any) -> None:
    required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    kwargs: dict[str, Any] = {"dest": f.name, "help": _help_text(f, required)}
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # X | None: the flag is optional
        (hint,) = [a for a in typing.get_args(hint) if a is not type(None)]
    if hint is bool:
        if f.default is not False:
            raise TypeError(f"{f.name}: a bool field must default to False (it becomes a store-true switch)")
        parser.add_argument(flag_name(f.name), action="store_true", **kwargs)
        return
    if typing.get_origin(hint) is Literal:
        kwargs["choices"] = list(typing.get_args(hint))
        kwargs["type"] = type(kwargs["choices"][0])
    else:
        kwargs["type"] = f.metadata.get("parse") or hint
    if required:
        kwargs["required"] = True
    else:
        kwargs["default"] = f.default
    parser.add_argument(flag_name(f.name), **kwargs)


def build_parser(commands: Mapping[tuple[str, ...], tuple[type[Command], Callable]]) -> argparse.ArgumentParser:
    """``dexfuture`` parser with a subcommand per key of ``commands`` (``("demos", "generate")`` nests)."""
    parser = _Parser(prog="dexfuture", description="dexfuture: demos, tracking floor, policies and the main job")
    top = parser.add_subparsers(dest="command", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    for path, (config_cls, _) in commands.items():
        subparsers = top
        if len(path) == 2:
            if path[0] not in groups:
                group = top.add_parser(path[0], help=GROUP_HELP.get(path[0]))
                groups[path[0]] = group.add_subparsers(dest=f"{path[0]}_cmd", required=True)
            subparsers = groups[path[0]]
        about = (config_cls.__doc__ or "").strip().splitlines()[0]
        leaf = subparsers.add_parser(path[-1], help=about, description=about)
        hints = typing.get_type_hints(config_cls)
        for f in dataclasses.fields(config_cls):
            _add_flag(leaf, f, hints[f.name])
        leaf.set_defaults(_command=path)
    return parser


def parse_command(
    argv: Sequence[str] | None, commands: Mapping[tuple[str, ...], tuple[type[Command], Callable]]
) -> tuple[Command, Callable]:
    """argv → (validated config, the function that runs it); a bad flag or value raises ``ValueError``."""
    namespace, unknown = build_parser(commands).parse_known_args(argv)
    if unknown:
        raise UsageError(
            f"unrecognized arguments: {' '.join(unknown)} (see `dexfuture {' '.join(namespace._command)} --help`)"
        )
    config_cls, function = commands[namespace._command]
    config = config_cls(**{f.name: getattr(namespace, f.name) for f in dataclasses.fields(config_cls)})
    return config, function
