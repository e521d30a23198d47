"""The tree is the architecture: which part of the product may import which, read from one table.

Imports are parsed (ast), not run: those inside functions count as much as those at the top, so a cycle cannot
hide behind a lazy import. The static checker runs here too, so README's one test command covers it.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "simvodis_data"
FOLDERS = ("core", "adapters", "manifests", "model", "pipeline")  # installed as simvodis_data.<folder>

# part: (its files, the other parts it may import). Listed from the ground up; a file belongs to the part with
# the longest path that holds it.
PARTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "core": (("core/",), ()),
    "manifests": (("manifests/",), ()),
    "fixtures": (("pipeline/fixtures/",), ()),
    # what the adapters share (the interface, the readers, recording's camera options) and the registry
    "adapter kit": (tuple(f"adapters/{name}.py" for name in ("__init__", "base", "files", "images", "texts", "cameras",
                                                             "depth", "recording", "archives", "archive_formats",
                                                             "overlay")),
                    ("core", "manifests")),
    "adapters": (("adapters/",), ("core", "manifests", "adapter kit")),
    "model": (("model/",), ("core",)),
    # pipeline's own ground: where work runs, the one forkserver, the lazy __init__ names
    "ground": (("pipeline/cluster.py", "pipeline/forkserver.py", "pipeline/lazy.py"), ("core",)),
    "storage": (("pipeline/storage/",), ("core", "ground",)),
    "download": (("pipeline/download.py",), ("core", "manifests")),
    "ingest": (("pipeline/ingest/",), ("core", "ground", "manifests", "adapter kit", "adapters", "storage")),
    "mix": (("pipeline/mix/",), ("core", "ground", "manifests", "storage", "ingest")),
    "stream": (("pipeline/stream/",), ("core", "ground", "storage")),
    "evaluate": (("pipeline/evaluate/",), ("core", "ground", "manifests", "model", "storage")),
    # infer and evaluate share the trajectory files through core/, not each other
    "infer": (("pipeline/infer/",), ("core", "ground", "adapter kit", "adapters", "model", "storage", "ingest")),
    "cli": (("pipeline/cli/",), ("core", "ground", "manifests", "adapter kit", "adapters", "model", "storage",
                                 "ingest", "mix", "stream", "evaluate", "infer", "fixtures", "download")),
    "faces": (("pipeline/__init__.py",), ()),
}
ALONE = {"adapters"}  # parts whose files never import one another: each adapter stands on the kit alone


def _files() -> list[Path]:
    return sorted(p for folder in FOLDERS for p in (ROOT / folder).rglob("*.py"))


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join((PACKAGE,) + (parts[:-1] if parts[-1] == "__init__" else parts))


def _file_of(module: str) -> Path | None:
    rel = Path(*module.split(".")[1:])
    for path in (ROOT / rel.with_suffix(".py"), ROOT / rel / "__init__.py"):
        if path.is_file():
            return path
    return None


def _imports(path: Path) -> set[str]:
    """Product modules that `path` imports (top level, inside functions, relative or absolute)."""
    here = _module(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == PACKAGE)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            if base.split(".")[0] != PACKAGE:
                continue
            for alias in node.names:  # `from package import module` imports the module
                sub = f"{base}.{alias.name}"
                found.add(sub if _file_of(sub) is not None else base)
    return {m for m in found if _file_of(m) is not None}


def _part(path: Path) -> str:
    rel = path.relative_to(ROOT).as_posix()
    best = max(((prefix, name) for name, (prefixes, _) in PARTS.items() for prefix in prefixes
                if rel == prefix or (prefix.endswith("/") and rel.startswith(prefix))),
               key=lambda pair: len(pair[0]), default=(None, None))
    return best[1]


GRAPH = {path: {_file_of(m) for m in _imports(path)} for path in _files()}


def test_every_product_file_has_a_part():
    assert [str(p.relative_to(ROOT)) for p in GRAPH if _part(p) is None] == []


def test_each_part_imports_only_the_parts_below_it():
    wrong = []
    for path, targets in GRAPH.items():
        mine = _part(path)
        allowed = set(PARTS[mine][1]) | ({mine} - ALONE)
        wrong += [f"{path.relative_to(ROOT)} ({mine}) -> {t.relative_to(ROOT)} ({_part(t)})"
                  for t in sorted(targets) if _part(t) not in allowed]
    assert wrong == []


def test_no_import_cycle_between_product_modules():
    state: dict[Path, int] = {}  # 1: on the current path, 2: done
    cycles: list[str] = []

    def visit(node: Path, trail: list[Path]) -> None:
        state[node] = 1
        for nxt in sorted(GRAPH.get(node, ())):
            if state.get(nxt) == 1:
                loop = trail[trail.index(nxt):] + [nxt]
                cycles.append(" -> ".join(str(p.relative_to(ROOT)) for p in loop))
            elif nxt not in state:
                visit(nxt, trail + [nxt])
        state[node] = 2

    for start in sorted(GRAPH):
        if start not in state:
            visit(start, [start])
    assert cycles == []


def test_the_rules_see_imports_inside_functions():
    """The parser is what the rules stand on: a lazy, relative import is found."""
    assert ROOT / "pipeline/cli/demo.py" in GRAPH[ROOT / "pipeline/cli/main.py"]


def test_the_adapter_kit_is_what_the_registry_skips():
    from simvodis_data import adapters
    assert set(PARTS["adapter kit"][0]) == {f"adapters/{name}.py" for name in adapters._SHARED | {"__init__"}}


@pytest.mark.slow
def test_the_static_checker_passes_on_the_product(tmp_path):
    """mypy over the product folders as they stand in the tree, seen under the installed name (the checkout's
    folders linked into a simvodis_data/ of their own: the imports resolve from the tree, not the install)."""
    pytest.importorskip("mypy")
    view = tmp_path / PACKAGE
    view.mkdir()
    for name in FOLDERS + ("__init__.py",):
        (view / name).symlink_to(ROOT / name)
    res = subprocess.run([sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml"),
                          "--cache-dir", str(ROOT / ".mypy_cache"), "-p", PACKAGE],
                         cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
