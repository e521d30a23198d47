"""Typer options from declared ones (core/options.py): a command's signature gets one typer.Option per field of an
options dataclass, and the values it parses come back as the fields that were given, checked.

Every generated option defaults to None ("not given"), so a command tells a given value from the declared
default: `train --resume` changes only the options given, and only the RUN ones.
"""
from __future__ import annotations

import dataclasses
import inspect
from typing import Any, Iterable, Optional

import typer

from ...core.errors import UsageError
from ...core.options import Spec, declared, default_of, flag_of, hints, problems


def _own_order(cls: type) -> list[dataclasses.Field]:
    """The option fields of `cls`, its own first, then each base's: `train --help` lists the run's options before
    the network's."""
    fields = {f.name: f for f, _ in declared(cls)}
    order: list[str] = []
    for klass in cls.__mro__:
        order += [n for n in vars(klass).get("__annotations__", {}) if n in fields and n not in order]
    return [fields[n] for n in order]


def text(f: dataclasses.Field, value: Any) -> str:
    """A value of option `f` as its command line writes it."""
    spec: Spec = f.metadata["option"]
    if spec.show is not None:
        return spec.show(value)
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def _is_switch(f: dataclasses.Field) -> bool:
    return isinstance(f.default, bool)


def parameters(cls: type, skip: Iterable[str] = ()) -> list[inspect.Parameter]:
    """Keyword-only parameters, one per command-line option of `cls` (not `skip`), each with its help."""
    kinds, out = hints(cls), []
    for f in _own_order(cls):
        spec: Spec = f.metadata["option"]
        if not spec.cli or f.name in skip:
            continue
        shown: bool | str = False  # typer shows "[default: ...]" from a string; the parsed default is None
        if _is_switch(f):
            annotation: Any = Optional[bool]
        else:
            default = default_of(f)
            if spec.follows is None and default is not None:
                shown = text(f, default)
            plain = kinds[f.name]
            args = [a for a in getattr(plain, "__args__", ()) if a is not type(None)]
            base = args[0] if len(args) == 1 and getattr(plain, "__origin__", None) is not tuple else plain
            annotation = Optional[str] if spec.parse or base not in (int, float, str) else Optional[base]
        out.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation,
                                     default=typer.Option(None, flag_of(f), help=spec.help, show_default=shown)))
    return out


def given(cls: type, values: dict) -> dict:
    """Pop `cls`'s options from a command's parsed `values`; return those given as field values (a switch given
    flips its default, a text is parsed), a UsageError naming the flag for a value that does not parse."""
    found = {}
    for f, spec in declared(cls):
        if f.name not in values:
            continue
        value = values.pop(f.name)
        if value is None:
            continue
        if _is_switch(f):
            value = not f.default
        elif spec.parse is not None:
            try:
                value = spec.parse(value)
            except UsageError:  # a parser that names the flag itself
                raise
            except ValueError as exc:
                raise UsageError(f"{flag_of(f)} {exc}") from None
        found[f.name] = value
    return found


def check(config: Any) -> None:
    """A UsageError naming the flag of the first option of a built config that fails its check."""
    for problem in problems(config, flag_of):
        raise UsageError(problem)


def flags(cls: type, fields: Iterable[str]) -> str:
    by_name = {f.name: f for f, _ in declared(cls)}
    return ", ".join(flag_of(by_name[n]) for n in fields)
