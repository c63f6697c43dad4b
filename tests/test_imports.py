"""The package's import graph, drawn from the code with `ast`: no cycle, and no import from a lower layer
to a higher one.

Layers, low to high (a module may import its own layer and any lower one):
    base        sedino_jax._version, sedino_jax.errors, sedino_jax.log, sedino_jax.io, sedino_jax.checkpoint,
                sedino_jax.checkpoint_manifest, sedino_jax.model_config, sedino_jax.home,
                sedino_jax.suite_names
    towers      sedino_jax.towers.*
    encoder     sedino_jax.encoder.*
    conversion  weights_conversion.* (reads PyTorch weights into the towers' and the aligner's configs)
    loading     sedino_jax.loading and the `sedino_jax` facade (checkpoints or raw sources)
    users       train.*, eval.*, sedino_jax.policies.*
    commands    sedino_jax.demo (a module, or a package with its stages, figures and report)
    cli         sedino_jax.cli.* (the `sedino` command: argument parsing, one module per command group)
The simulator (sedino_jax.sim.*) stands apart: it imports only base and itself, and only users, commands
and cli import it. Imports inside functions and under `if TYPE_CHECKING:` count like the others.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sedino_jax", "weights_conversion", "train", "eval")
LAYERS = ("base", "towers", "encoder", "conversion", "loading", "users", "commands", "cli")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules `name` imports (anywhere in its body)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def resolve(target: str) -> str | None:  # the module itself, else its nearest package in `modules`
        while target and target not in modules:
            target = target.rpartition(".")[0]
        return target or None

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            # `from pkg import mod` imports pkg.mod where that is a module, else a name of pkg
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        found.update(t for t in map(resolve, targets) if t and t != name)
    return found


def _in(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def layer(name: str) -> str:
    if _in(name, "sedino_jax.cli"):
        return "cli"
    if _in(name, "sedino_jax.demo"):
        return "commands"
    if name in ("sedino_jax._version", "sedino_jax.errors", "sedino_jax.log", "sedino_jax.io",
                "sedino_jax.checkpoint", "sedino_jax.checkpoint_manifest", "sedino_jax.model_config",
                "sedino_jax.home", "sedino_jax.suite_names"):
        return "base"
    if name in ("sedino_jax", "sedino_jax.loading"):
        return "loading"
    for prefix, group in (("sedino_jax.towers", "towers"), ("sedino_jax.encoder", "encoder"),
                          ("weights_conversion", "conversion"), ("sedino_jax.sim", "sim"),
                          ("sedino_jax.policies", "users"), ("train", "users"), ("eval", "users")):
        if _in(name, prefix):
            return group
    raise AssertionError(f"{name} belongs to no layer: add it to tests/test_imports.py")


def _allowed(source: str, target: str) -> bool:
    src, dst = layer(source), layer(target)
    if src == "sim":
        return dst in ("base", "sim")
    if dst == "sim":
        return src in ("sim", "users", "commands", "cli")
    return LAYERS.index(dst) <= LAYERS.index(src)


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def test_the_graph_is_drawn_from_the_code(graph):
    # a few edges this test must see, so that a parser that finds nothing cannot pass the checks below
    assert "sedino_jax.towers.layers" in graph["sedino_jax.towers.dinov2"]  # from sedino_jax.towers import
    assert "weights_conversion.dinov2" in graph["sedino_jax.loading"]  # inside a function
    assert "sedino_jax.towers.clip" in graph["weights_conversion.clip"]  # under TYPE_CHECKING
    assert {"sedino_jax.towers", "sedino_jax.encoder", "weights_conversion"} <= set(graph)


def test_no_import_from_a_lower_layer_to_a_higher_one(graph):
    bad = sorted(f"{src} ({layer(src)}) imports {dst} ({layer(dst)})"
                 for src, targets in graph.items() for dst in targets if not _allowed(src, dst))
    assert not bad, "\n".join(bad)


def test_nothing_below_loading_imports_the_converters(graph):
    below = ("base", "towers", "encoder")
    bad = sorted(src for src, targets in graph.items()
                 if layer(src) in below and any(layer(t) == "conversion" for t in targets))
    assert not bad


def test_no_import_cycle(graph):
    # Tarjan's strongly connected components: a cycle is a component of more than one module
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in graph.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    assert not cycles, cycles


def _imports_argparse(path: Path) -> bool:
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "argparse" for a in node.names):
            return True
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "argparse":
            return True
    return False


def test_only_the_commands_package_parses_arguments():
    """Argument parsing lives in sedino_jax.cli; the modules that compute take typed arguments."""
    modules = _modules()
    parsing = sorted(name for name, path in modules.items() if _imports_argparse(path))
    assert parsing and all(layer(name) == "cli" for name in parsing), parsing


def test_the_command_parser_is_built_without_jax():
    """`sedino --help` builds every parser; the heavy imports wait for a command's work."""
    import subprocess
    import sys

    code = ("import sys; from sedino_jax.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('jax', 'mujoco', 'torch', 'flax') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr[-2000:]


def test_the_choices_written_out_for_the_parser_are_the_librarys():
    from sedino_jax import suite_names
    from sedino_jax.cli.env import SUITE_CHOICES
    from sedino_jax.cli.train import ENCODER_CHOICES
    from sedino_jax.policies.collect import SUITE_CHOICES as collect_suites
    from sedino_jax.policies.encoders import NAMES
    from sedino_jax.sim import libero, tasks

    assert SUITE_CHOICES == collect_suites and ENCODER_CHOICES == NAMES
    assert suite_names.HAND_WRITTEN == tasks.SUITES and suite_names.LIBERO == libero.LIBERO_SUITES


def test_a_cycle_and_an_upward_import_would_be_caught(tmp_path):
    """The checks above on a made-up graph: they can fail."""
    assert not _allowed("sedino_jax.towers.dinov2", "weights_conversion.dinov2")
    assert not _allowed("sedino_jax.encoder.encoder", "sedino_jax.loading")
    assert not _allowed("sedino_jax.sim.env", "sedino_jax.towers.dinov2")
    assert _allowed("sedino_jax.loading", "weights_conversion.dinov2")
    assert _allowed("sedino_jax.cli.eval", "sedino_jax.demo.run")
    assert not _allowed("sedino_jax.demo.run", "sedino_jax.cli.encode")  # the layer above the demo's
    assert layer("sedino_jax.demo") == layer("sedino_jax.demo.figures") == "commands"
    parser = tmp_path / "p.py"
    parser.write_text("def f():\n    from argparse import Namespace\n")
    assert _imports_argparse(parser)
    path = tmp_path / "m.py"
    path.write_text("from . import other\nimport weights_conversion.dinov2\n")
    modules = {"pkg.m": path, "pkg.other": path, "weights_conversion.dinov2": path}
    assert _imports("pkg.m", path, modules) == {"pkg.other", "weights_conversion.dinov2"}
