"""Options declared once: a dataclass field holds an option's default, its help, its check and what it changes;
the command line (pipeline/cli/options.py), run.json, checkpoints and --resume all read it from there.

A new option is one `option(...)` field in its dataclass (TrainConfig, IngestOptions, InferOptions): its flag,
its help, the check of a typed value and of a value read back from a file all follow from it.
"""
from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

from .errors import flag

# What an option changes. Kept apart because they are used apart: NETWORK fields are a checkpoint's model
# fields (rebuilding the network, `train --init`, the run-against-checkpoint check); TRAINING fields only steer
# learning and come from the command line even when --init brings the network; RUN fields are the only ones a
# --resume may change.
NETWORK = "network"   # what a network computes from given weights: architecture, eps, strides, input normalisation
TRAINING = "training"  # how it learns: optimiser, losses, what trains
RUN = "run"           # how the run goes: its length, logs, checkpoints, device

Check = Callable[[Any], Optional[str]]  # the problem in a few words ("must be at least 1"), None when fine


@dataclass(frozen=True)
class Spec:
    help: str
    role: str | None = None   # NETWORK, TRAINING or RUN (training options); None elsewhere
    check: Check | None = None
    flag: str | None = None   # the command line's name when not --name; a switch's flag flips the default
    cli: bool = True          # False: the command sets it from its own arguments (run_dir from --out)
    parse: Callable[[str], Any] | None = None  # the command line's text to the value (sizes, lists)
    follows: str | None = None  # the command line leaves it unset (None): the command derives it from this
    show: Callable[[Any], str] | None = None  # a value as the command line writes it, where not "a,b" or str()


def option(default: Any, help: str, *, role: str | None = None, check: Check | None = None,
           flag: str | None = None, cli: bool = True, parse: Callable[[str], Any] | None = None,
           follows: str | None = None, show: Callable[[Any], str] | None = None) -> Any:
    """A dataclass field that is an option (see Spec); a list or dict default is copied for each instance."""
    spec = Spec(help, role, check, flag, cli, parse, follows, show)
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata={"option": spec})
    return dataclasses.field(default=default, metadata={"option": spec})


def declared(cls: type) -> Iterator[tuple[dataclasses.Field, Spec]]:
    """The option fields of a dataclass (class or instance), in declaration order."""
    for f in dataclasses.fields(cls):
        if "option" in f.metadata:
            yield f, f.metadata["option"]


def names(cls: type, role: str | None = None) -> tuple[str, ...]:
    return tuple(f.name for f, spec in declared(cls) if role is None or spec.role == role)


def role_of(cls: type, name: str) -> str | None:
    return dataclasses.fields(cls)[[f.name for f in dataclasses.fields(cls)].index(name)].metadata["option"].role


def flag_of(f: dataclasses.Field) -> str:
    spec: Spec = f.metadata["option"]
    if spec.flag:
        return spec.flag
    if f.default is True:  # a switch on by default is turned off
        return "--no-" + flag(f.name)[2:]
    return flag(f.name)


def default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls if isinstance(cls, type) else type(cls))


def conform(value: Any, hint: Any) -> tuple[bool, Any]:
    """(fits, value as the field holds it) for a value read from a file (JSON): ints are not bools, a float
    takes an int, a tuple or list comes as a list; nothing is converted from text."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        for arm in args:
            fits, held = conform(value, arm)
            if fits:
                return True, held
        return False, value
    if hint is type(None):
        return value is None, value
    if hint is bool:
        return type(value) is bool, value
    if hint is int:
        return type(value) is int, value
    if hint is float:
        fits = type(value) in (int, float)  # nan and inf fit: the checks refuse them, naming the option
        return fits, float(value) if fits else value
    if hint is str:
        return isinstance(value, str), value
    if hint is Path:
        return isinstance(value, (str, Path)), value
    if origin in (tuple, list) and isinstance(value, (list, tuple)):
        kinds = [args[0]] * len(value) if origin is list or (len(args) == 2 and args[1] is Ellipsis) else list(args)
        if len(kinds) != len(value):
            return False, value
        held = [conform(v, k) for v, k in zip(value, kinds)]
        if not all(fits for fits, _ in held):
            return False, value
        return True, origin(v for _, v in held)
    if origin is dict:
        return isinstance(value, dict), value
    return False, value


def problems(config: Any, name: Callable[[dataclasses.Field], str] = lambda f: f.name) -> list[str]:
    """Each option of a dataclass instance whose value does not fit its type or its check, as "NAME problem",
    then the config's `conflicts` (options wrong only together); `name` writes an option's name (a flag)."""
    found = []
    kinds = hints(config)
    by_name = {f.name: f for f in dataclasses.fields(config)}
    for f, spec in declared(config):
        value = getattr(config, f.name)
        fits, _ = conform(value, kinds[f.name])
        if not fits:
            found.append(f"{name(f)} must be {describe(kinds[f.name])}, got {value!r}")
        elif spec.check is not None and value is not None and (problem := spec.check(value)):
            found.append(f"{name(f)} {problem}, got {value!r}")
    if not found and hasattr(config, "conflicts"):
        found += config.conflicts(lambda field: name(by_name[field]))
    return found


def from_record(cls: type, record: Any, *, fixed: dict | None = None) -> tuple[Any, list[str]]:
    """(an instance of `cls` from a JSON object, the problems of its fields as "name problem" lines). Options the
    record lacks take their declared default (an older file); keys that are not options are passed over; `fixed`
    are non-option fields the caller sets."""
    if not isinstance(record, dict):
        return None, [f"must be a JSON object, got {type(record).__name__}"]
    kinds, values, bad = hints(cls), dict(fixed or {}), []
    for f, _ in declared(cls):
        if f.name not in record:
            continue
        fits, held = conform(record[f.name], kinds[f.name])
        if fits:
            values[f.name] = held
        else:
            bad.append(f"{f.name} must be {describe(kinds[f.name])}, got {record[f.name]!r}")
    if bad:
        return None, bad
    config = cls(**values)
    return config, problems(config)


def describe(hint: Any) -> str:
    """A type in the words an error line uses."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        arms = [describe(a) for a in args if a is not type(None)]
        return " or ".join(arms) + (" or null" if type(None) in args else "")
    if origin in (tuple, list):
        inner = describe(args[0]) if args else "value"
        count = "" if origin is list or (len(args) == 2 and args[1] is Ellipsis) else f"{len(args)} "
        return f"a list of {count}{inner.removeprefix('an ').removeprefix('a ')}s"
    words = {bool: "true or false", int: "an integer", float: "a number", str: "a string", Path: "a path"}
    return words.get(hint, getattr(hint, "__name__", str(hint)))


# Checks: each returns the problem, or None.
def at_least(least: float) -> Check:
    return lambda value: None if math.isfinite(value) and value >= least else f"must be at least {least:g}"


def between(low: float, high: float) -> Check:
    return lambda value: None if math.isfinite(value) and low <= value <= high else f"must be from {low:g} to {high:g}"


def positive(value: float) -> str | None:
    return None if math.isfinite(value) and value > 0 else "must be above 0"


class one_of:
    """The check of an option with a few allowed values (its `choices`)."""

    def __init__(self, *choices: Any):
        self.choices = choices

    def __call__(self, value: Any) -> str | None:
        return None if value in self.choices else f"must be one of {', '.join(map(str, self.choices))}"


def all_at_least(least: int) -> Check:
    return lambda values: None if all(v >= least for v in values) else f"must each be at least {least}"


DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


def device_name(value: str) -> str | None:
    return None if DEVICE.fullmatch(value) else "must be auto, cpu, cuda or cuda:N"


def numbers(kind: Callable[[str], Any], count: int | None = None, sep: str = ",") -> Callable[[str], Any]:
    """A parser of "a,b,c" into a tuple of `count` numbers (any count when None)."""

    def parse(text: str) -> tuple:
        try:
            values = tuple(kind(v) for v in text.split(sep))
        except ValueError:
            values = ()
        if not values or (count is not None and len(values) != count):
            many = f"{count} numbers" if count else "numbers"
            raise ValueError(f"wants {many} separated by {sep!r}, got {text!r}")
        return values

    return parse
