"""Dataclass fields as command-line options and as JSON, from one description of each field.

The hyper-parameter dataclasses (:class:`~manyhands.learn.npg.NPGArgs`,
:class:`~manyhands.learn.config.TrainConfig`...) document each field with a string
literal right under it. That one place gives everything else:

* :func:`add_options` -- an argparse option per field: ``--{prefix-}{name}``, its
  help the field's docstring plus the dataclass default, its type (and choices,
  for a ``Literal``) from the annotation. Every option defaults to None, so that
  ``train --resume`` can tell the flags given from the ones left out;
* :func:`given_fields` / :func:`option_values` -- back from the parsed arguments
  to field values, and from an instance to what each option stands for;
* :func:`to_plain` / :func:`from_plain` -- a dataclass as JSON-ready data
  (``asdict``) and back, every field's type checked, unknown keys refused with a
  :class:`~manyhands.errors.UserError` naming the field.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import numbers
import textwrap
import types
import typing
from pathlib import Path
from typing import Any, Literal

from manyhands.errors import UserError


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass and of its dataclass bases, by field name."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):  # no source (a frozen app): the help falls back to metadata only
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, after in itertools.pairwise(body):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[node.target.id] = " ".join(after.value.value.split())
    for f in dataclasses.fields(cls):
        if "help" in f.metadata:
            docs[f.name] = f.metadata["help"]
    return docs


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """The resolved annotations of a dataclass (they are strings under postponed evaluation)."""
    return typing.get_type_hints(cls)


def _unwrap(tp: Any) -> tuple[Any, bool]:
    """(the type without ``| None``, whether None is allowed)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], len(args) < len(typing.get_args(tp))
    return tp, False


def default_of(f: dataclasses.Field) -> Any:
    """A field's default (its factory called), or ``dataclasses.MISSING``."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def dest(prefix: str, name: str) -> str:
    """The argparse ``dest`` of field ``name`` under ``prefix`` (``bc`` + ``epochs`` -> ``bc_epochs``)."""
    return f"{prefix}_{name}" if prefix else name


def flag(prefix: str, name: str) -> str:
    """The option string of field ``name`` under ``prefix`` (``--bc-epochs``)."""
    return "--" + dest(prefix, name).replace("_", "-")


def _shown(value: Any) -> str:
    """A default as a user would type it."""
    if isinstance(value, tuple):
        return " ".join(map(str, value))
    return str(value)


def add_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, prefix: str = "",
                exclude: typing.Iterable[str] = (), note: dict[str, str] | None = None) -> list[str]:
    """An option for each field of ``cls`` (nested dataclasses excepted); returns the field names added.

    ``note`` adds text to some fields' help (e.g. which algorithms use them).
    """
    docs, hints, note = field_docs(cls), _hints(cls), note or {}
    added = []
    for f in dataclasses.fields(cls):
        tp, _ = _unwrap(hints[f.name])
        if f.name in exclude or not f.init or dataclasses.is_dataclass(tp):
            continue
        default = default_of(f)
        text = " ".join(filter(None, (docs.get(f.name, ""), note.get(f.name, ""))))
        if default is not dataclasses.MISSING and default not in (None, ""):
            text += f" (default {_shown(default)})"
        kwargs: dict[str, Any] = {"dest": dest(prefix, f.name), "default": None, "help": text}
        if typing.get_origin(tp) is Literal:
            choices = typing.get_args(tp)
            kwargs.update(choices=choices, type=type(choices[0]))
        elif tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(tp) is tuple:
            kwargs.update(nargs="+", type=typing.get_args(tp)[0], metavar=f.name.upper())
        elif tp in (int, float, str, Path):
            kwargs["type"] = tp
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no command-line form for {tp!r}")
        parser.add_argument(flag(prefix, f.name), **kwargs)
        added.append(f.name)
    return added


def given_fields(args: argparse.Namespace, cls: type, prefix: str = "",
                 names: typing.Iterable[str] | None = None) -> dict[str, Any]:
    """The fields of ``cls`` whose option was given on the command line, by field name."""
    names = set(names) if names is not None else {f.name for f in dataclasses.fields(cls)}
    given = {}
    for f in dataclasses.fields(cls):
        value = getattr(args, dest(prefix, f.name), None)
        if f.name in names and value is not None:
            given[f.name] = tuple(value) if isinstance(value, list) else value
    return given


def option_values(instance: Any, prefix: str = "") -> dict[str, Any]:
    """What each option of ``instance``'s fields stands for in it, by argparse dest."""
    return {dest(prefix, f.name): getattr(instance, f.name) for f in dataclasses.fields(instance)}


# ---- JSON ---------------------------------------------------------------------------------
def to_plain(instance: Any) -> dict[str, Any]:
    """``asdict`` made JSON-ready (paths as strings, tuples as lists)."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, Path):
            return str(value)
        return value

    return plain(dataclasses.asdict(instance))


def _kind_name(tp: Any) -> str:
    """How a type reads in an error message."""
    if tp is float:
        return "a number"
    if tp is bool:
        return "true or false"
    if tp in (str, Path):
        return "a string"
    if tp is int:
        return "an integer"
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(map(repr, typing.get_args(tp)))
    if typing.get_origin(tp) is tuple:
        return f"a list of {_kind_name(typing.get_args(tp)[0]).split(' ', 1)[-1]}s"
    if typing.get_origin(tp) is dict or tp is dict:
        return "an object"
    return f"a {getattr(tp, '__name__', tp)}"


def _checked(tp: Any, value: Any, name: str, overrides: dict[str, type]) -> Any:
    """``value`` as a field of type ``tp`` (nested dataclasses built); UserError naming ``name``."""
    tp, optional = _unwrap(tp)
    if value is None and optional:
        return None
    if dataclasses.is_dataclass(tp):
        return from_plain(tp, value, name, overrides)
    origin = typing.get_origin(tp)
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    elif tp in (str, Path):
        ok = isinstance(value, str)
    elif origin is Literal:
        ok = isinstance(value, str) and value in typing.get_args(tp)
    elif origin is tuple:
        if not isinstance(value, (list, tuple)):
            ok = False
        else:
            return tuple(_checked(typing.get_args(tp)[0], v, f"{name} (each)", overrides) for v in value)
    elif origin is dict or tp is dict:
        ok = isinstance(value, dict)
    else:
        ok = True  # Any
    if not ok:
        raise UserError(f"{name} must be {_kind_name(tp)}{' or null' if optional else ''}, got {value!r}")
    return Path(value) if tp is Path else value


def from_plain(cls: type, data: Any, name: str = "", overrides: dict[str, type] | None = None) -> Any:
    """Inverse of :func:`to_plain`: unknown keys refused, each field's type checked, absent ones defaulted.

    ``overrides`` maps a dotted field name to the dataclass it holds when that is not
    the annotation (a subclass picked by another field, as ``algo_args`` by ``algo``).
    """
    overrides = overrides or {}
    where = f"{name}: " if name else ""
    if not isinstance(data, dict):
        raise UserError(f"{where}must be an object of {cls.__name__} fields, got {data!r}")
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise UserError(f"{where}unknown field(s) {', '.join(map(repr, unknown))} (not in {cls.__name__})")
    missing = [k for k, f in known.items() if k not in data and default_of(f) is dataclasses.MISSING]
    if missing:
        raise UserError(f"{where}missing field(s) {', '.join(missing)}")
    hints = _hints(cls)
    values = {}
    for key, value in data.items():
        full = f"{name}.{key}" if name else key
        values[key] = _checked(overrides.get(full, hints[key]), value, full, overrides)
    try:
        return cls(**values)
    except UserError as exc:
        raise UserError(f"{where}{exc}") from None
