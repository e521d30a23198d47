"""Mix recipes: which datasets (and sequences) a mix draws triplets from, and how many times each.

A recipe is a TOML file (the shipped variants are manifests/recipes/<variant>.toml):

    name = "o"
    description = "outdoor: KITTI raw and Malaga"
    drop_test_scenes = true            # leave whole test scenes out instead of refusing the mix

    [[source]]
    dataset = "kitti"                  # a DATA/<dataset>/ folder
    sequences = ["2011_09_26_*"]       # optional: names or shell patterns (default: every sequence)
    repeat = 2                         # or: proportion = 0.3 (share of the mix) or choose = 5000 (a count)
    replace = true                     # optional, with choose: more than the source has, triplets repeated

A source with no weight takes every triplet of the split once, as the paper's mixes do.
"""
from __future__ import annotations

import fnmatch
import math
import re
import tomllib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from ...core.errors import InputError, UsageError
from ...core.text_file import read_text_file
from ..storage.location import is_name
from ...manifests import ROOT as MANIFESTS

RECIPES = MANIFESTS / "recipes"
WEIGHTS = ("repeat", "proportion", "choose")
TOP_KEYS = {"name", "description", "drop_test_scenes", "source"}
SOURCE_KEYS = {"dataset", "sequences", "replace", *WEIGHTS}
MAX_RECIPE_BYTES = 1 << 20
PATTERN = re.compile(r"[A-Za-z0-9._*?\[\]!-]+")  # a name, or a shell pattern of names
# A weight sizes the mix's plan (and its disk): repeat beyond a thousand copies of every triplet is a slip, and
# a choose beyond what exists is refused against the triplets found (target_counts), unless `replace = true`.
MAX_REPEAT, MAX_CHOOSE = 1000, 10**12
TOML_WHERE = re.compile(r"\s*\(at line (\d+), column \d+\)")
SOURCE_HEADER = re.compile(r"^\s*\[\[\s*source\s*\]\]")


@dataclass(frozen=True)
class RecipeSource:
    """One [[source]] entry of a recipe: a dataset, the sequences it draws from and its weight."""

    dataset: str
    sequences: tuple[str, ...] | None  # names or fnmatch patterns; None = all
    weight: str  # one of WEIGHTS
    value: float
    replace: bool = False  # choose may exceed the triplets there are (they repeat)

    def matches(self, names: list[str]) -> list[str]:
        """The sequence names this source selects; a pattern that selects nothing is an error."""
        if self.sequences is None:
            return list(names)
        chosen = []
        for pattern in self.sequences:
            hits = fnmatch.filter(names, pattern)
            if not hits:
                raise UsageError(f"recipe source {self.dataset!r}: no sequence matches {pattern!r} "
                                 f"(it has {len(names)}: {', '.join(names[:5])}{', ...' if len(names) > 5 else ''})")
            chosen += [h for h in hits if h not in chosen]
        return chosen


@dataclass(frozen=True)
class Recipe:
    name: str
    sources: tuple[RecipeSource, ...]
    drop_test_scenes: bool = False
    description: str = ""
    kind: str = "recipe"  # "variant" for the shipped ones (it names them in messages)

    def to_dict(self) -> dict:
        return {"name": self.name, "kind": self.kind, "description": self.description,
                "drop_test_scenes": self.drop_test_scenes,
                "sources": [{**asdict(s), "sequences": None if s.sequences is None else list(s.sequences)}
                            for s in self.sources]}


def variants() -> list[str]:
    return sorted(p.stem for p in RECIPES.glob("*.toml"))


def variant(name: str) -> Recipe:
    """A shipped variant (k, o, r, i, a) by name."""
    path = RECIPES / f"{name}.toml"
    if not path.is_file():
        raise UsageError(f"unknown variant {name!r}; shipped: {', '.join(variants())}")
    return replace(load_recipe(path), kind="variant")


def load_recipe(path: str | Path) -> Recipe:
    """Parse and check a recipe file; every mistake is an InputError naming the file (and line, where TOML
    or a [[source]] table gives one)."""
    path = Path(path).expanduser()
    text = read_text_file(path, MAX_RECIPE_BYTES, "TOML recipe")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        where = TOML_WHERE.search(str(exc))
        raise InputError(path, f"not a valid TOML recipe: {TOML_WHERE.sub('', str(exc))}",
                         line=int(where.group(1)) if where else None) from None
    except RecursionError:
        raise InputError(path, "not a valid TOML recipe: nested too deeply") from None
    unknown = set(doc) - TOP_KEYS
    if unknown:
        raise InputError(path, f"unknown key(s) {', '.join(sorted(unknown))}; a recipe has {', '.join(sorted(TOP_KEYS))}")
    entries = doc.get("source")
    if not isinstance(entries, list) or not entries:
        raise InputError(path, "no [[source]] tables: a recipe names at least one dataset")
    lines = [n for n, line in enumerate(text.split("\n"), start=1) if SOURCE_HEADER.match(line)]
    sources = tuple(_source(path, i, e, lines[i - 1] if len(lines) == len(entries) else None)
                    for i, e in enumerate(entries, start=1))
    drop = doc.get("drop_test_scenes", False)
    if not isinstance(drop, bool):
        raise InputError(path, "drop_test_scenes must be true or false")
    for key in ("name", "description"):
        if not isinstance(doc.get(key, ""), str):
            raise InputError(path, f"{key} must be a string")
    recipe = Recipe(doc.get("name", path.stem), sources, drop, doc.get("description", ""))
    _check_proportions(path, recipe)
    return recipe


def _source(path: Path, i: int, entry, line: int | None) -> RecipeSource:
    where = f"[[source]] #{i}"
    fail = lambda message: InputError(path, f"{where}: {message}", line=line)
    if not isinstance(entry, dict):
        raise fail("is not a table")
    unknown = set(entry) - SOURCE_KEYS
    if unknown:
        raise fail(f"unknown key(s) {', '.join(sorted(unknown))}; allowed: {', '.join(sorted(SOURCE_KEYS))}")
    dataset = entry.get("dataset")
    if not is_name(dataset):
        raise fail(f"dataset must be a DATA folder name ([A-Za-z0-9._-]+, not . or ..), got {dataset!r}")
    seqs = entry.get("sequences")
    if seqs is not None and (not isinstance(seqs, list) or not seqs or not all(
            isinstance(s, str) and PATTERN.fullmatch(s) and s not in (".", "..") for s in seqs)):
        raise fail("sequences must be a non-empty list of sequence names or shell patterns of them "
                   "([A-Za-z0-9._-] and * ? [ ] !)")
    given = [w for w in WEIGHTS if w in entry]
    if len(given) > 1:
        raise fail(f"give one of {', '.join(WEIGHTS)}, not {' and '.join(given)}")
    weight = given[0] if given else "repeat"
    value = entry.get(weight, 1)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0 or (
            isinstance(value, float) and not math.isfinite(value)):
        raise fail(f"{weight} must be a number >= 0, got {value!r}")
    if weight == "choose" and not (isinstance(value, int) and value <= MAX_CHOOSE):
        raise fail(f"choose is a count of triplets (an integer up to {MAX_CHOOSE}), got {value!r}")
    if weight == "repeat" and value > MAX_REPEAT:
        raise fail(f"repeat of {value!r} is more than {MAX_REPEAT}")
    if weight == "proportion" and not 0 < value <= 1:
        raise fail(f"proportion is a share of the mix in (0, 1], got {value!r}")
    replace = entry.get("replace", False)
    if not isinstance(replace, bool):
        raise fail(f"replace must be true or false, got {replace!r}")
    if replace and weight != "choose":
        raise fail("replace goes with choose (repeat and proportion repeat triplets anyway)")
    return RecipeSource(dataset, None if seqs is None else tuple(seqs), weight, float(value), replace)


def _check_proportions(path: Path, recipe: Recipe) -> None:
    shares = [s.value for s in recipe.sources if s.weight == "proportion"]
    if not shares:
        return
    total = sum(shares)
    if len(shares) == len(recipe.sources) and abs(total - 1) > 1e-6:
        raise InputError(path, f"proportions sum to {total:g}; when every source is a proportion they must sum to 1")
    if len(shares) < len(recipe.sources) and total >= 1:
        raise InputError(path, f"proportions sum to {total:g}; with repeat/choose sources beside them they must sum to less than 1")


def target_counts(sources: list[RecipeSource], available: list[int]) -> list[int]:
    """How many triplets each source contributes, given how many it has.

    repeat r: round(r * n); choose c: c; proportion p: p * M, where M is the mix size that makes the fixed
    (repeat/choose) sources the remaining share, or, when every source is a proportion, the number of
    triplets they have together (the mix is as long as taking everything once, rebalanced).
    """
    fixed = [round(s.value * n) if s.weight == "repeat" else int(s.value) if s.weight == "choose" else None
             for s, n in zip(sources, available)]
    share = sum(s.value for s in sources if s.weight == "proportion")
    if share:
        rest = sum(f for f in fixed if f is not None)
        total = rest / (1 - share) if rest else sum(n for s, n in zip(sources, available) if s.weight == "proportion")
        fixed = [f if f is not None else round(s.value * total) for s, f in zip(sources, fixed)]
    for s, n, t in zip(sources, available, fixed):
        if t > 0 and n == 0:
            raise UsageError(f"recipe source {s.dataset!r} asks for {t} triplets but has none in this split")
        if s.weight == "choose" and t > n and not s.replace:
            raise UsageError(f"recipe source {s.dataset!r}: choose = {t} is more than the {n} triplets it has in "
                             "this split; choose at most that many, or add replace = true to repeat triplets")
    return fixed
