"""Stage configs on the command line: options built from a frozen ``Config`` dataclass.

A field becomes the option ``--field-name`` (or ``metadata["flag"]``) with the field's default and
``metadata["help"]``; ``int``, ``float``, ``str``, ``bool`` (``--x`` / ``--no-x``), ``Literal[...]``
(choices) and ``X | None`` types are supported; fields with ``metadata["mode"]`` form one required,
mutually exclusive group (``--average`` | ``--random`` | ...). Fields with ``metadata["cli"] = False`` (nested
rule objects) stay out of the CLI. ``metadata["percent"] = True`` shows a 0-1 share as a percentage
on the command line. So defaults and help live once, in the Config.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from dataclasses import MISSING

from pipeline.errors import InputError


def option(default, help: str, **meta):
    """A dataclass field with CLI help (and optional ``flag``, ``percent``, ``cli`` metadata)."""
    if isinstance(default, (list, dict, set)) or dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata={"help": help, **meta})
    return dataclasses.field(default=default, metadata={"help": help, **meta})


def _base_type(hint):
    """(python type or None, choices or None, optional?) of a type hint."""
    optional = False
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        optional = len(args) < len(typing.get_args(hint))
        hint = args[0] if len(args) == 1 else hint
        origin = typing.get_origin(hint)
    if origin is typing.Literal:
        choices = typing.get_args(hint)
        return type(choices[0]), choices, optional
    return (hint if hint in (int, float, str, bool) else None), None, optional


def cli_fields(config_class) -> list[tuple[dataclasses.Field, type, tuple | None]]:
    """The fields of ``config_class`` the CLI exposes, with their type and choices."""
    hints = typing.get_type_hints(config_class)
    out = []
    for f in dataclasses.fields(config_class):
        if not f.metadata.get("cli", True) or "help" not in f.metadata:
            continue
        kind, choices, _ = _base_type(hints[f.name])
        if kind is None:
            continue
        out.append((f, kind, choices))
    return out


def _default(f: dataclasses.Field):
    return f.default if f.default is not MISSING else f.default_factory()


def flag_of(f: dataclasses.Field) -> str:
    return f.metadata.get("flag", "--" + f.name.replace("_", "-"))


def add_config_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, config_class,
                       skip: tuple[str, ...] = (), title: str | None = None) -> None:
    """Add one option per CLI field of ``config_class`` (defaults and help from the Config)."""
    group = parser.add_argument_group(title) if title else parser
    modes = None
    for f, kind, choices in cli_fields(config_class):
        if f.name in skip:
            continue
        default = _default(f)
        help_text = f.metadata["help"].replace("%", "%%")  # argparse formats help with %
        dest = f"{config_class.__module__}.{config_class.__qualname__}.{f.name}"
        if f.metadata.get("mode"):  # one of a required, mutually exclusive set of modes
            modes = modes or parser.add_mutually_exclusive_group(required=True)
            if kind is bool:
                modes.add_argument(flag_of(f), dest=dest, action="store_true", default=None, help=help_text)
            else:
                modes.add_argument(flag_of(f), dest=dest, type=kind, default=None, help=help_text,
                                   metavar=f.metadata.get("metavar", f.name.upper()))
            continue
        if kind is bool:
            group.add_argument(flag_of(f), dest=dest, action=argparse.BooleanOptionalAction, default=default,
                               help=f"{help_text} (default: {'on' if default else 'off'})")
            continue
        shown = default
        if f.metadata.get("percent") and default is not None:
            shown = 100.0 * default
        unit = " %%" if f.metadata.get("percent") else ""
        default_text = "none" if shown is None else f"{shown:g}" if isinstance(shown, float) else str(shown)
        group.add_argument(flag_of(f), dest=dest, type=kind, choices=choices, default=None,
                           metavar=None if choices else f.metadata.get("metavar", f.name.upper()),
                           help=f"{help_text} (default {default_text}{unit})")


def config_from_args(config_class, args: argparse.Namespace, **overrides):
    """A ``config_class`` from the parsed options (only those given on the command line change
    the defaults), then ``overrides``. InputError (one line) for a value the Config rejects."""
    values = {}
    for f, _, _ in cli_fields(config_class):
        dest = f"{config_class.__module__}.{config_class.__qualname__}.{f.name}"
        value = getattr(args, dest, None)
        if value is None or (isinstance(value, bool) and value == _default(f)):
            continue
        values[f.name] = value / 100.0 if f.metadata.get("percent") else value
    values.update(overrides)
    try:
        return config_class(**values)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{config_class.__module__.rsplit('.', 1)[-1]} options: {exc}") from None
