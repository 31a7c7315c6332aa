"""The layering of docs/architecture.md, checked on the source: no import runs upward, no two modules import each
other (directly or around a circle, function-level imports included), and every registered expert is documented."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from twoxplat.experts import base

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "twoxplat"

#: Layer of each top-level part of the package: a module may import its own part or any lower layer. The core
#: (below 1) is ordered too: errors, cache, sh, then cameras and console, then gaussians and runtime.
LAYERS = {
    "twoxplat": 0, "errors": 0, "cache": 0, "sh": 0, "cameras": 0.1, "console": 0.1, "gaussians": 0.2, "runtime": 0.2,
    "io": 1, "render": 1, "metrics": 1,
    "experts": 2, "synthetic": 2,
    "training": 3,
    "pipeline": 4,
    "cli": 5, "__main__": 6,
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _imports(name: str) -> set[str]:
    """The package modules that ``name`` imports anywhere in its file (function level and TYPE_CHECKING too):
    ``from pkg import sub`` counts as an import of the module ``pkg.sub``, ``from pkg import obj`` of ``pkg``."""
    path = MODULES[name]
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                module = ".".join(package[: len(package) - node.level + 1] + ([module] if module else []))
            for alias in node.names:
                found.add(f"{module}.{alias.name}" if f"{module}.{alias.name}" in MODULES else module)
    return {m for m in found if m in MODULES and m != name}


GRAPH = {name: _imports(name) for name in MODULES}


def _part(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def test_every_part_has_a_layer():
    assert {_part(m) for m in MODULES} <= set(LAYERS), {_part(m) for m in MODULES} - set(LAYERS)


def test_no_import_runs_upward_or_sideways():
    """Within a layer only a part's own modules; across layers only downward (io, render and metrics, for one,
    do not know each other)."""
    wrong = sorted(f"{a} -> {b}" for a, targets in GRAPH.items() for b in targets
                   if _part(a) != _part(b) and LAYERS[_part(b)] >= LAYERS[_part(a)])
    assert not wrong, wrong


def test_no_import_cycle():
    """Tarjan's strongly connected components of the module graph: each must be a single module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for name in sorted(MODULES):
        if name not in index:
            visit(name)
    assert not cycles, cycles


def test_the_experts_never_see_a_stage_config():
    """Experts read their own options dataclass (filled by the stage), so they import nothing of pipeline/."""
    assert not [m for m in MODULES if m.startswith("twoxplat.experts") and any(
        t.startswith("twoxplat.pipeline") for t in GRAPH[m])]


@pytest.mark.parametrize("role", base.ROLES)
def test_each_registered_expert_has_its_adapter_and_options(role):
    from dataclasses import fields

    from twoxplat.pipeline.poses import PosesConfig
    from twoxplat.pipeline.splat import SplatConfig

    stage = {"geometry": PosesConfig, "appearance": SplatConfig}[role]
    for expert in base.experts(role):
        adapter = expert.load()
        assert callable(adapter.run)
        options = expert.options_for(stage())  # every field of the expert's options is a stage option
        assert {f.name for f in fields(options)} <= {f.name for f in fields(stage)}


def test_the_architecture_page_names_every_expert_and_layer():
    page = (REPO / "docs" / "architecture.md").read_text()
    for expert in base.EXPERTS:
        assert f"`{expert.name}`" in page and expert.adapter.replace(".", "/") + ".py" in page, expert.name
    for part in LAYERS:
        if part not in ("twoxplat", "__main__"):
            assert f"`{part}" in page, part
