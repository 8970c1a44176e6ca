"""Imports run one way: cli -> stages -> core, and train -> synthgen; no import cycles.

Every `import` and `from ... import` in synthgen/ and train/ counts, the ones inside
functions too (a lazy import is still a dependency). Run this file as a script to print the
graph: `.venv/bin/python tests/test_import_layers.py`.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# What each synthgen package may import (besides itself and the bare `synthgen` package,
# which holds only __version__). The order is the flow of docs/architecture.md, "Module map".
ALLOWED: dict[str, set[str]] = {
    "synthgen.core": set(),
    "synthgen.assets": {"synthgen.core"},
    "synthgen.scene": {"synthgen.core", "synthgen.assets"},
    "synthgen.render": {"synthgen.core", "synthgen.assets", "synthgen.scene"},
    "synthgen.finish": {"synthgen.core", "synthgen.assets", "synthgen.scene"},
    "synthgen.dataset": {"synthgen.core", "synthgen.assets", "synthgen.scene", "synthgen.render", "synthgen.finish"},
    "synthgen.inspect": {
        "synthgen.core",
        "synthgen.assets",
        "synthgen.scene",
        "synthgen.render",
        "synthgen.finish",
        "synthgen.dataset",
    },
}
# The trainer reads datasets; it never draws with, samples from or renders through synthgen.
# train.demo, the end-to-end job, is the one module that drives every stage. train.marn.crop_render, the
# refinement's renderer in the loop, is the one that renders: through synthgen's Mitsuba backend and
# its scene specs (camera, material), so a refinement crop looks like the dataset's renders.
TRAIN_ALLOWED = {"synthgen", "synthgen.core", "synthgen.assets", "synthgen.dataset"}
TRAIN_RENDERER = "train.marn.crop_render"
TRAIN_RENDERER_ALLOWED = TRAIN_ALLOWED | {"synthgen.render", "synthgen.scene"}
TOP_LEVEL = {"synthgen.cli", "synthgen.qa"}  # entry points: may import any stage, imported by no stage

# What each part of the trainer may import of the trainer, bottom to top (docs/architecture.md, "Module map").
# Evaluation never imports the run (the loop, run folders): a run is scored through it, not the other way.
_TRAIN_BASE = {"train.geometry", "train.backbones", "train.data", "train.method"}
TRAIN_LAYERS: dict[str, set[str]] = {
    "train": set(),
    "train.geometry": set(),
    "train.backbones": set(),
    "train.data": {"train.geometry"},
    "train.method": {"train.geometry", "train.data"},
    "train.ppn": _TRAIN_BASE,
    "train.marn": _TRAIN_BASE | {"train.ppn"},
    "train.evaluation": {"train.geometry", "train.data", "train.method"},
    "train.e2e": _TRAIN_BASE | {"train.ppn", "train.marn", "train.evaluation"},
    "train.registry": {"train.method", "train.ppn", "train.marn", "train.e2e"},
    "train.run": _TRAIN_BASE | {"train.ppn", "train.marn", "train.evaluation", "train.e2e", "train.registry"},
}
TRAIN_ENTRY_POINTS = {"train.__main__", "train.demo"}  # may import any part of the trainer


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of synthgen/ and train/."""
    out = {}
    for package in ("synthgen", "train"):
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (the longest project module each import names)."""
    files = module_files()
    graph: dict[str, set[str]] = defaultdict(set)
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    module = ".".join([*base, node.module] if node.module else base)
                else:
                    module = node.module or ""
                targets = [module] + [f"{module}.{alias.name}" for alias in node.names]
            else:
                continue
            for target in targets:
                while target and target not in files:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    for name in files:
        graph.setdefault(name, set())
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def package_of(module: str) -> str:
    """synthgen.scene.sampler -> synthgen.scene; synthgen.cli -> synthgen.cli; train.ppn.decode -> train.ppn."""
    return ".".join(module.split(".")[:2])


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = defaultdict(set)
    for a, targets in graph.items():
        out.setdefault(package_of(a), set())
        for b in targets:
            if package_of(a) != package_of(b):
                out[package_of(a)].add(package_of(b))
    return out


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import edge that runs against the layers, as 'a -> b (why)'."""
    bad = []
    for a, targets in sorted(graph.items()):
        pa = package_of(a)
        for b in sorted(targets):
            pb = package_of(b)
            if pa == pb or pb == "synthgen":
                continue
            if pa.startswith("synthgen") and pb.startswith("train"):
                bad.append(f"{a} -> {b} (synthgen never imports train)")
            elif pa.startswith("train") and pb.startswith("train"):
                if pa not in TRAIN_ENTRY_POINTS and pb not in TRAIN_LAYERS.get(pa, set()):
                    allowed = sorted(TRAIN_LAYERS.get(pa, set())) or "nothing of train"
                    bad.append(f"{a} -> {b} ({pa} may import only {allowed})")
            elif pa in ALLOWED and pb not in ALLOWED[pa]:
                bad.append(f"{a} -> {b} ({pa} may import only {sorted(ALLOWED[pa]) or 'nothing'})")
            elif pb in TOP_LEVEL and not pa.startswith("train"):
                bad.append(f"{a} -> {b} ({pb} is an entry point; no stage imports it)")
            elif a == TRAIN_RENDERER and pb not in TRAIN_RENDERER_ALLOWED:
                bad.append(f"{a} -> {b} (the trainer's renderer imports only {sorted(TRAIN_RENDERER_ALLOWED)})")
            elif pa.startswith("train") and a not in ("train.demo", TRAIN_RENDERER) and pb not in TRAIN_ALLOWED:
                bad.append(f"{a} -> {b} (the trainer imports only {sorted(TRAIN_ALLOWED)})")
    return bad


def test_the_graph_sees_lazy_and_relative_imports():
    graph = import_graph()
    # the sample maker imports the renderer factory inside a function: it must still be an edge.
    assert "synthgen.render.factory" in graph["synthgen.dataset.sample_maker"]
    assert "synthgen.dataset.manifest" in graph["train.data.streams"]


def test_no_import_cycle_between_modules():
    assert cycles(import_graph()) == []


def test_no_import_cycle_between_packages():
    assert cycles(package_graph(import_graph())) == []


def test_imports_run_from_cli_through_the_stages_to_core_and_from_train_to_synthgen():
    assert layer_violations(import_graph()) == []


def test_a_backwards_import_is_reported():
    graph = import_graph()
    graph["synthgen.core.geometry"] = graph["synthgen.core.geometry"] | {"synthgen.scene.spec"}
    graph["synthgen.dataset.shards"] = graph["synthgen.dataset.shards"] | {"train.data.streams"}
    graph["train.run.loop"] = graph["train.run.loop"] | {"synthgen.inspect.preview"}
    bad = layer_violations(graph)
    assert any(v.startswith("synthgen.core.geometry -> synthgen.scene.spec") for v in bad)
    assert any(v.startswith("synthgen.dataset.shards -> train.data.streams") for v in bad)
    assert any(v.startswith("train.run.loop -> synthgen.inspect.preview") for v in bad)
    graph["train.evaluation.evaluate"] = graph["train.evaluation.evaluate"] | {"train.run.loop"}
    graph["train.geometry.camera"] = graph["train.geometry.camera"] | {"train.ppn.decode"}
    bad = layer_violations(graph)
    assert any(v.startswith("train.evaluation.evaluate -> train.run.loop") for v in bad)
    assert any(v.startswith("train.geometry.camera -> train.ppn.decode") for v in bad)
    graph["synthgen.scene.spec"] = graph["synthgen.scene.spec"] | {"synthgen.core.geometry"}
    assert cycles(package_graph(graph)) != []


if __name__ == "__main__":
    g = import_graph()
    for pkg, targets in sorted(package_graph(g).items()):
        print(f"{pkg:<18} -> {', '.join(sorted(targets)) or '-'}")
    print("module cycles:", cycles(g) or "none")
    print("package cycles:", cycles(package_graph(g)) or "none")
    print("layer violations:", "\n  ".join(["", *layer_violations(g)]) if layer_violations(g) else "none")
