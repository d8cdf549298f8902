"""The package's layers import one way: every import (module level and function-local) of a module goes
to its own layer or a lower one, and the package's parts import each other without a cycle.

``LAYERS`` is the one table of layer membership (the README points here); a module belongs to the
entry of its longest matching dotted prefix. A new module must be placed in the table.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "textdreamer"

# (layer, members) from the bottom up; an import may go to the same row or one above it in this list.
LAYERS = (
    (
        "ground",  # schema, data on disk, environment, scoring, world generation, checkpoint format
        (
            "textdreamer",
            "textdreamer.errors",
            "textdreamer.brain_config",
            "textdreamer.policy_config",
            "textdreamer.run_config",
            "textdreamer.config",
            "textdreamer.checkpoint",
            "textdreamer.data",
            "textdreamer.env",
            "textdreamer.eval",
            "textdreamer.world",
        ),
    ),
    ("models", ("textdreamer.brains", "textdreamer.policy")),  # brains, graph policy, ATD, SGCA, encoders
    ("navigation", ("textdreamer.agents",)),  # rollout, agents, the trained policy agent, frozen brains served
    ("training", ("textdreamer.train",)),
    (
        "apps",
        (
            "textdreamer.pipeline",
            "textdreamer.report",
            "textdreamer.ablate",
            "textdreamer.viz",
            "textdreamer.commands",
            "textdreamer.cli",
            "textdreamer.__main__",  # python -m textdreamer
        ),
    ),
)
RANK = {prefix: i for i, (_, members) in enumerate(LAYERS) for prefix in members}

# Function-local imports of the package's own modules, outside the apps layer (whose subcommands
# defer torch/matplotlib until a handler runs): {module: why}.
LAZY = {"textdreamer.data.featurize": "the MiniLM encoder (torch) loads only when text features are computed"}


def layer_of(module: str) -> int | None:
    """Rank of the longest prefix of ``module`` in LAYERS (None: not placed)."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in RANK:
            return RANK[".".join(parts[:n])]
    return None


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str) -> bool:
    path = SRC.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imports(path: Path) -> list[tuple[str, int, bool]]:
    """[(imported textdreamer module, line, function-local)] of one source file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    top = {id(n) for n in tree.body}
    name = module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            parts = package[: len(package) - node.level + 1] if node.level else []
            base = ".".join(parts + ([node.module] if node.module else []))
            # ``from .pkg import name``: the submodule pkg.name where it is one, else pkg
            targets = sorted({f"{base}.{a.name}" if is_module(f"{base}.{a.name}") else base for a in node.names})
        else:
            continue
        out += [(t, node.lineno, id(node) not in top) for t in targets if t.split(".")[0] == "textdreamer"]
    return out


def all_imports() -> dict[str, list[tuple[str, int, bool]]]:
    return {module_name(p): imports(p) for p in sorted(PACKAGE.rglob("*.py"))}


def upward_imports(graph: dict[str, list[tuple[str, int, bool]]]) -> list[str]:
    """One line per import that goes to a higher layer than its module's."""
    bad = []
    for mod, targets in graph.items():
        for target, line, local in targets:
            if layer_of(target) > layer_of(mod):
                bad.append(
                    f"{mod} (line {line}{', function-local' if local else ''}) imports {target}: "
                    f"layer {LAYERS[layer_of(mod)][0]} -> {LAYERS[layer_of(target)][0]}"
                )
    return bad


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``edges`` as [a, b, ..., a], or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state and (cyc := visit(m)):
                return cyc
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(edges):
        if n not in state and (cyc := visit(n)):
            return cyc
    return None


def test_every_module_has_a_layer():
    missing = [m for m in all_imports() if layer_of(m) is None]
    assert not missing, f"modules missing from LAYERS in tests/test_layers.py: {', '.join(missing)}"


def test_imports_go_to_the_same_or_a_lower_layer():
    bad = upward_imports(all_imports())
    assert not bad, "imports that go up a layer:\n" + "\n".join(bad)


def test_an_upward_import_is_reported():
    """The check itself: a brains module importing the trainer is named with its line and layers."""
    graph = all_imports()
    graph["textdreamer.brains.brain"] = [
        *graph["textdreamer.brains.brain"],
        ("textdreamer.train.policy_trainer", 7, True),
    ]
    assert (
        "textdreamer.brains.brain (line 7, function-local) imports textdreamer.train.policy_trainer: "
        "layer models -> training"
    ) in upward_imports(graph)


@pytest.mark.parametrize("depth", [2, None], ids=["parts", "modules"])
def test_no_import_cycle(depth):
    """No cycle among the package's parts (textdreamer.X) nor among its modules, function-local imports included."""
    graph = all_imports()
    known = set(graph)
    edges: dict[str, set[str]] = {}
    for mod, targets in graph.items():
        src = ".".join(mod.split(".")[:depth])
        for target, _, _ in targets:
            dst = ".".join(target.split(".")[:depth])
            if dst != src and (depth or dst in known):
                edges.setdefault(src, set()).add(dst)
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_function_local_imports_only_defer_heavy_modules():
    """Below the apps layer, the package's own modules are imported at module level (LAZY: the exceptions)."""
    apps = RANK["textdreamer.cli"]
    bad = [
        f"{mod} (line {line}) imports {target} inside a function"
        for mod, targets in all_imports().items()
        for target, line, local in targets
        if local and layer_of(mod) < apps and mod not in LAZY
    ]
    assert not bad, "hidden imports (move them to the module's top or list the module in LAZY):\n" + "\n".join(bad)


def test_the_cli_parser_loads_without_torch():
    """Why the apps layer keeps its torch/matplotlib imports in the handlers: ``textdreamer --help`` stays light."""
    code = "import sys, textdreamer.cli as c; c.build_parser(); print([m for m in ('torch', 'matplotlib', 'transformers') if m in sys.modules])"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == "[]", f"building the CLI parser imported {out.stdout.strip()}"
