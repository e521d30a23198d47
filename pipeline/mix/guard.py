"""The leakage guard: no mix holds a frame of a test scene.

What is a test scene is each source's own fact, written by ingest from its adapter (ingest.json, per sequence:
`test_scene`, `test_scene_reason`; docs/FORMAT.md) or seen in its frames.parquet (a sequence with test frames):
pipeline/mix/sources.py reads both. The guard knows no dataset's names.
"""
from __future__ import annotations

from ...core.errors import InputError
from .sources import SourceInfo
from .recipes import Recipe


class LeakageError(InputError, ValueError):
    """The mix would hold frames of test scenes. `path` is the recipe's label ("variant a"), which begins the
    message as the subject of its sentence."""

    def __str__(self) -> str:
        return f"{self.path} {self.message}"


def held_out_scenes(recipe: Recipe, infos: dict[str, SourceInfo], names: list[list[str]]) -> dict[tuple[str, str], str]:
    """(dataset, sequence) -> why, for every selected sequence that is a test scene."""
    return {(s.dataset, q): why for s, seqs in zip(recipe.sources, names) for q in seqs
            if (why := infos[s.dataset].test_scenes.get(q))}


def refuse(label: str, leaks: dict[tuple[str, str], str], counts: dict[tuple[str, str], int]) -> LeakageError:
    lines = [f"would put {len(leaks)} test scene(s) into the mix; refused. Offending scenes:"]
    lines += [f"  {ds}/{seq}: {why} ({counts.get((ds, seq), 0)} triplets)" for (ds, seq), why in sorted(leaks.items())]
    lines.append("Leave them out with `sequences = [...]` in the recipe, or set drop_test_scenes = true.")
    return LeakageError(label, "\n".join(lines))
