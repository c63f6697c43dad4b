"""The project's own code comes in readable pieces: no function longer than FUNCTION_LINES and no module
longer than MODULE_LINES in sedino_jax, train, eval and weights_conversion (tests and benchmarks aside),
counted from the code with `ast`. A function's length runs from its `def` (or first decorator) to its last
line, nested functions and methods counted on their own as well as inside their parent."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sedino_jax", "weights_conversion", "train", "eval")
FUNCTION_LINES = 100
MODULE_LINES = 400

# Code still over the limits, each with why; an entry goes once its code is split (the last test below fails
# on an entry that no longer needs to be here). Keys: "path::qualified.name" and "path".
ALLOWED_FUNCTIONS: dict[str, str] = {}
ALLOWED_MODULES: dict[str, str] = {}


def function_lengths(source: str) -> dict[str, int]:
    """Qualified name ("Class.method", "outer.inner") -> lines, of every function in `source`."""
    lengths: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    first = min([child.lineno] + [d.lineno for d in child.decorator_list])
                    lengths[name] = child.end_lineno - first + 1
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return lengths


def _sources() -> dict[str, str]:
    return {p.relative_to(ROOT).as_posix(): p.read_text(encoding="utf-8")
            for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _long_functions() -> dict[str, int]:
    return {f"{path}::{name}": n for path, source in _sources().items()
            for name, n in function_lengths(source).items() if n > FUNCTION_LINES}


def _long_modules() -> dict[str, int]:
    return {path: n for path, source in _sources().items() if (n := len(source.splitlines())) > MODULE_LINES}


def test_no_function_is_longer_than_the_limit():
    bad = sorted(f"{k}: {n} lines" for k, n in _long_functions().items() if k not in ALLOWED_FUNCTIONS)
    assert not bad, f"functions over {FUNCTION_LINES} lines (split them into named steps):\n" + "\n".join(bad)


def test_no_module_is_longer_than_the_limit():
    bad = sorted(f"{k}: {n} lines" for k, n in _long_modules().items() if k not in ALLOWED_MODULES)
    assert not bad, f"modules over {MODULE_LINES} lines (one module per concept):\n" + "\n".join(bad)


def test_the_allow_lists_name_only_code_still_over_the_limits():
    stale = sorted(set(ALLOWED_FUNCTIONS) - set(_long_functions())) + sorted(
        set(ALLOWED_MODULES) - set(_long_modules()))
    assert not stale, "no longer over the limit (remove from the allow-list):\n" + "\n".join(stale)


def test_the_count_is_the_code_s_own():
    """Lengths of made-up code, counted by hand: a decorated method, a nested function, one-liners."""
    body = "\n".join(f"    x{i} = {i}" for i in range(FUNCTION_LINES))  # FUNCTION_LINES lines
    source = (
        "import functools\n"                          # 1
        "class A:\n"                                  # 2
        "    @functools.cache\n"                      # 3  the decorator counts
        "    def method(self):\n"                     # 4
        "        return 1\n"                          # 5
        "def outer():\n"                              # 6
        "    def inner():\n"                          # 7
        "        pass\n"                              # 8
        f"{body}\n"                                   # 9 .. 8 + FUNCTION_LINES
        "    return inner\n"                          # 9 + FUNCTION_LINES
        "async def tiny(): pass\n"
    )
    assert function_lengths(source) == {"A.method": 3, "outer": FUNCTION_LINES + 4, "outer.inner": 2,
                                        "tiny": 1}
    assert function_lengths(source)["outer"] > FUNCTION_LINES  # this one would be caught
    # the tree's own counts see the functions it holds (a parser that found nothing would pass the rest)
    assert function_lengths((ROOT / "sedino_jax/demo/report.py").read_text())["render"] >= 10
