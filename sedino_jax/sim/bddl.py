"""A reader for LIBERO's task files (BDDL, a PDDL dialect): `parse_file(path)` / `parse(text)` -> `Task`.

A file is one s-expression `(define (problem NAME) (:domain D) (:language ...) (:regions ...) (:fixtures ...)
(:objects ...) (:obj_of_interest ...) (:init ...) (:goal ...))`. Regions are named `TARGET_REGION` after the
object they sit on, as LIBERO names them (`main_table_plate_region`, `wooden_cabinet_1_top_region`); the
init and goal predicates refer to objects, fixtures and those region names. Every error is a SedinoError
naming the file, the line and what was expected.

One section beyond LIBERO's, `(:sedino ...)`, optional, says what the hand-written tabletop suites (their
files are `bddl_files/sedino/SUITE/NN_*.bddl`, read by `sim.tasks`) need and BDDL has no words for; every
field is optional and the section is read into `Task.sedino` (None without it; LIBERO's files have none):
    (:shuffle OBJ ...)         these objects swap their `:init` places per seed (a random permutation)
    (:drawer (MIN MAX))        the cabinet drawer's initial opening is drawn from this range (m)
    (:place OBJ (DX DY))       where the expert sets OBJ down, relative to its goal region's centre (m)
    (:max_steps N)             the episode's step limit
"""

from __future__ import annotations

import dataclasses
import os
import re

from sedino_jax.errors import SedinoError

# Predicate name (lower case, as LIBERO matches them) -> arity. LIBERO's files write "Turnon" and "TurnOn".
PREDICATES = {"on": 2, "in": 2, "open": 1, "close": 1, "turnon": 1, "turnoff": 1}
SPELLING = dict(on="On", **{"in": "In"}, open="Open", close="Close", turnon="TurnOn", turnoff="TurnOff")
SECTIONS = (":domain", ":language", ":regions", ":fixtures", ":objects", ":obj_of_interest", ":init", ":goal")
SECTIONS += (":sedino",)  # this project's extension (the module's docstring)
SEDINO_FIELDS = (":shuffle", ":drawer", ":place", ":max_steps")
REQUIRED = (":language", ":regions", ":fixtures", ":objects", ":init", ":goal")
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


@dataclasses.dataclass(frozen=True)
class Region:
    """A placement region on `target` (the table, a fixture or an object). `ranges`: (x_min, y_min, x_max,
    y_max) rectangles in the target's frame (empty for a fixture's own sub-region such as a drawer's
    `top_region`); `yaw_rotation`: (min, max) yaw ranges in radians (empty: yaw 0)."""

    name: str  # the full name, TARGET_LOCAL: what predicates refer to
    local: str  # the name written in the file (plate_region, top_region)
    target: str
    ranges: tuple[tuple[float, float, float, float], ...] = ()
    yaw_rotation: tuple[tuple[float, float], ...] = ()


@dataclasses.dataclass(frozen=True)
class Predicate:
    """An atomic predicate: `name` in PREDICATES (lower case), its arguments, and the line it was read on."""

    name: str
    args: tuple[str, ...]
    line: int = 0

    def __str__(self) -> str:
        return f"({SPELLING[self.name]} {' '.join(self.args)})"


@dataclasses.dataclass(frozen=True)
class Sedino:
    """The `(:sedino ...)` section (see the module's docstring); `line` is where it opens."""

    shuffle: tuple[str, ...] = ()
    drawer: tuple[float, float] | None = None
    place: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    max_steps: int | None = None
    line: int = 0


@dataclasses.dataclass(frozen=True)
class Task:
    problem: str
    domain: str
    language: str  # the file's `:language` line (LIBERO's benchmark prompts with `instruction_from_filename`)
    regions: dict[str, Region]  # full name -> region, in file order
    fixtures: dict[str, str]  # instance name -> category, in file order
    objects: dict[str, str]  # instance name -> category, in file order
    obj_of_interest: tuple[str, ...]
    init: tuple[Predicate, ...]
    goal: tuple[Predicate, ...]  # a conjunction
    source: str = "<text>"
    sedino: Sedino | None = None  # the (:sedino ...) section, if the file has one


def instruction_from_filename(filename: str) -> str:
    """The instruction LIBERO's benchmark gives a task: its file name with underscores as spaces, without a
    leading `SCENE_PREFIX_SCENEn_` (`KITCHEN_SCENE3_turn_on_the_stove.bddl` -> "turn on the stove")."""
    stem = os.path.basename(filename)
    stem = stem[: -len(".bddl")] if stem.endswith(".bddl") else stem
    match = re.match(r"^[A-Z][A-Z_]*SCENE\d+_", stem)
    if match:
        stem = stem[match.end() :]
    return " ".join(stem.split("_"))


# ---------------------------------------------------------------- s-expressions with line numbers
@dataclasses.dataclass(frozen=True)
class _Atom:
    text: str
    line: int


@dataclasses.dataclass(frozen=True)
class _List:
    items: tuple
    line: int  # the line of the opening parenthesis


def _fail(source: str, line: int, message: str) -> SedinoError:
    return SedinoError(f"{source}:{line}: {message}")


def _read(text: str, source: str) -> _List:
    stack: list[tuple[int, list]] = []
    top: list = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        line = line.split(";", 1)[0]
        for token in re.findall(r"\(|\)|[^\s()]+", line):
            if token == "(":
                stack.append((line_no, []))
            elif token == ")":
                if not stack:
                    raise _fail(source, line_no, "unbalanced ')': expected '(' before it")
                start, items = stack.pop()
                node = _List(tuple(items), start)
                (stack[-1][1] if stack else top).append(node)
            else:
                if token.lower() in SECTIONS and stack and not stack[-1][1] and len(stack) > 2:
                    # a section inside another: some '(' before it was never closed
                    raise _fail(
                        source,
                        stack[-2][0],
                        f"unclosed '(' (the section ({token} ...) of line {line_no} is nested in it); "
                        "expected a matching ')'",
                    )
                (stack[-1][1] if stack else top).append(_Atom(token, line_no))
    if stack:
        raise _fail(source, stack[-1][0], "unclosed '(': expected a matching ')' before the end of the file")
    lists = [node for node in top if isinstance(node, _List)]
    if len(top) != 1 or not lists:
        line = top[1].line if len(top) > 1 else 1
        raise _fail(source, line, "expected exactly one top-level (define ...) form")
    return lists[0]


def _atom(node, source: str, what: str) -> str:
    if not isinstance(node, _Atom):
        raise _fail(source, node.line, f"expected {what}, got a parenthesised list")
    return node.text


def _number(node, source: str) -> float:
    text = _atom(node, source, "a number")
    if not _NUMBER.match(text):
        raise _fail(source, node.line, f"expected a number, got {text!r}")
    return float(text)


def _numbers(node, n: int, source: str, what: str) -> tuple[float, ...]:
    if not isinstance(node, _List) or len(node.items) != n:
        raise _fail(source, node.line, f"expected {what}: a list of {n} numbers")
    return tuple(_number(x, source) for x in node.items)


def _keyword(node: _List, source: str) -> str:
    if not node.items or not isinstance(node.items[0], _Atom):
        raise _fail(source, node.line, "expected a section such as (:objects ...)")
    return node.items[0].text.lower()


def _typed_names(node: _List, source: str) -> dict[str, str]:
    """`a b - category c - other` -> {a: category, b: category, c: other}."""
    out: dict[str, str] = {}
    pending: list[_Atom] = []
    items = list(node.items[1:])
    i = 0
    while i < len(items):
        text = _atom(items[i], source, "a name or '-'")
        if text == "-":
            if i + 1 >= len(items) or not pending:
                raise _fail(source, items[i].line, "expected 'NAME - CATEGORY'")
            category = _atom(items[i + 1], source, "a category after '-'")
            for name in pending:
                if name.text in out:
                    raise _fail(source, name.line, f"{name.text!r} declared twice; expected unique names")
                out[name.text] = category
            pending = []
            i += 2
        else:
            pending.append(items[i])
            i += 1
    if pending:
        raise _fail(
            source, pending[0].line, f"{pending[0].text!r} has no category; expected 'NAME - CATEGORY'"
        )
    return out


def _regions(node: _List, source: str) -> dict[str, Region]:
    regions: dict[str, Region] = {}
    for entry in node.items[1:]:
        if not isinstance(entry, _List) or not entry.items:
            raise _fail(source, entry.line, "expected a region (NAME (:target T) [(:ranges ...)] ...)")
        local = _atom(entry.items[0], source, "a region name")
        target, ranges, yaws = None, (), ()
        for field in entry.items[1:]:
            if not isinstance(field, _List) or not field.items:
                raise _fail(
                    source, field.line, "expected (:target ...), (:ranges ...) or (:yaw_rotation ...)"
                )
            key = _keyword(field, source)
            if key == ":target":
                if len(field.items) != 2:
                    raise _fail(source, field.line, "expected (:target NAME)")
                target = _atom(field.items[1], source, "a target name")
            elif key == ":ranges":
                ranges = tuple(_ranges(field, 4, source, "(x_min y_min x_max y_max)"))
                for r in ranges:
                    if r[2] < r[0] or r[3] < r[1]:
                        raise _fail(
                            source, field.line, f"range {r} has max < min; expected x_min y_min x_max y_max"
                        )
            elif key == ":yaw_rotation":
                yaws = tuple(_ranges(field, 2, source, "(yaw_min yaw_max)"))
            else:
                raise _fail(
                    source,
                    field.line,
                    f"unknown region field {key!r}; expected :target, :ranges or :yaw_rotation",
                )
        if target is None:
            raise _fail(source, entry.line, f"region {local!r} has no (:target NAME)")
        name = f"{target}_{local}"
        if name in regions:
            raise _fail(source, entry.line, f"region {name!r} declared twice")
        regions[name] = Region(name, local, target, ranges, yaws)
    return regions


def _ranges(field: _List, n: int, source: str, what: str):
    if len(field.items) != 2 or not isinstance(field.items[1], _List):
        raise _fail(source, field.line, f"expected ({field.items[0].text} ({what} ...))")
    for item in field.items[1].items:
        yield _numbers(item, n, source, what)


def _predicate(node, source: str) -> Predicate:
    if not isinstance(node, _List) or not node.items:
        raise _fail(source, node.line, "expected a predicate such as (On OBJECT REGION)")
    name = _atom(node.items[0], source, "a predicate name").lower()
    if name not in PREDICATES:
        raise _fail(
            source,
            node.line,
            f"unknown predicate {node.items[0].text!r}; expected one of On, In, Open, Close, TurnOn, TurnOff",
        )
    args = tuple(_atom(a, source, "a name") for a in node.items[1:])
    if len(args) != PREDICATES[name]:
        raise _fail(
            source, node.line, f"{node.items[0].text} takes {PREDICATES[name]} argument(s), got {len(args)}"
        )
    return Predicate(name, args, node.line)


def _goal(node: _List, source: str) -> tuple[Predicate, ...]:
    if len(node.items) != 2:
        raise _fail(source, node.line, "expected (:goal (And PREDICATE ...))")
    body = node.items[1]
    if (
        isinstance(body, _List)
        and body.items
        and isinstance(body.items[0], _Atom)
        and body.items[0].text.lower() == "and"
    ):
        return tuple(_predicate(p, source) for p in body.items[1:])
    return (_predicate(body, source),)


def _sedino(node: _List, objects: dict[str, str], source: str) -> Sedino:
    """The (:sedino ...) section; names must be declared objects."""
    fields: dict = {"place": {}}
    for field in node.items[1:]:
        key = _keyword(field, source) if isinstance(field, _List) else ""
        if key not in SEDINO_FIELDS:
            shown = key or _atom(field, source, "a field")
            raise _fail(
                source, field.line, f"unknown field {shown!r}; expected one of {', '.join(SEDINO_FIELDS)}"
            )
        if key != ":place" and key[1:] in fields:
            raise _fail(source, field.line, f"({key} ...) appears twice")
        args = field.items[1:]
        if key == ":shuffle":
            names = tuple(_atom(a, source, "an object name") for a in args)
            if not names or any(n not in objects for n in names):
                raise _fail(source, field.line, "expected (:shuffle OBJECT ...) naming declared objects")
            fields["shuffle"] = names
        elif key == ":drawer":
            if len(args) != 1:
                raise _fail(source, field.line, "expected (:drawer (MIN MAX))")
            lo, hi = _numbers(args[0], 2, source, "(MIN MAX)")
            if hi < lo:
                raise _fail(source, field.line, f"drawer range ({lo} {hi}) has max < min; expected (MIN MAX)")
            fields["drawer"] = (lo, hi)
        elif key == ":place":
            obj = _atom(args[0], source, "an object name") if len(args) == 2 else None
            if obj not in objects:
                raise _fail(source, field.line, "expected (:place OBJECT (DX DY)) naming a declared object")
            if obj in fields["place"]:
                raise _fail(source, field.line, f"(:place {obj} ...) appears twice")
            fields["place"][obj] = _numbers(args[1], 2, source, "(DX DY)")
        else:
            text = _atom(args[0], source, "a step count") if len(args) == 1 else ""
            if not text.isdigit() or int(text) < 1:
                raise _fail(source, field.line, "expected (:max_steps N) with N a positive integer")
            fields["max_steps"] = int(text)
    return Sedino(**fields, line=node.line)


def parse(text: str, source: str = "<text>") -> Task:
    """The task a BDDL text describes; `source` names it in errors."""
    root = _read(text, source)
    head = root.items
    if len(head) < 2 or not isinstance(head[0], _Atom) or head[0].text.lower() != "define":
        raise _fail(source, root.line, "expected (define (problem NAME) ...)")
    problem_node = head[1]
    if (
        not isinstance(problem_node, _List)
        or len(problem_node.items) != 2
        or _atom(problem_node.items[0], source, "'problem'").lower() != "problem"
    ):
        raise _fail(source, problem_node.line, "expected (problem NAME) after define")
    problem = _atom(problem_node.items[1], source, "a problem name")
    found: dict[str, _List] = {}
    for node in head[2:]:
        if not isinstance(node, _List):
            raise _fail(source, node.line, f"expected a section such as (:objects ...), got {node.text!r}")
        key = _keyword(node, source)
        if key not in SECTIONS:
            raise _fail(source, node.line, f"unknown section {key!r}; expected one of {', '.join(SECTIONS)}")
        if key in found:
            raise _fail(source, node.line, f"section {key} appears twice")
        found[key] = node
    for key in REQUIRED:
        if key not in found:
            raise _fail(source, root.line, f"missing section ({key} ...)")
    domain = ""
    if ":domain" in found:
        domain = " ".join(_atom(x, source, "a domain name") for x in found[":domain"].items[1:])
    language = " ".join(_atom(x, source, "words") for x in found[":language"].items[1:])
    regions = _regions(found[":regions"], source)
    fixtures = _typed_names(found[":fixtures"], source)
    objects = _typed_names(found[":objects"], source)
    for name in objects:
        if name in fixtures:
            raise _fail(source, found[":objects"].line, f"{name!r} is both a fixture and an object")
    interest = ()
    if ":obj_of_interest" in found:
        interest = tuple(_atom(x, source, "a name") for x in found[":obj_of_interest"].items[1:])
    init = tuple(_predicate(p, source) for p in found[":init"].items[1:])
    goal = _goal(found[":goal"], source)
    # a region may target something the file does not declare (LIBERO's goal files name a bowl_drainer_1):
    # it is kept and ignored, as LIBERO does; predicates must name declared things
    entities = set(fixtures) | set(objects)
    known = entities | set(regions)
    for p in init + goal:
        for arg in p.args:
            if arg not in known:
                raise _fail(
                    source,
                    p.line,
                    f"{p.name} refers to {arg!r}; expected a declared object, fixture or "
                    "region (TARGET_REGION)",
                )
    sedino = _sedino(found[":sedino"], objects, source) if ":sedino" in found else None
    return Task(problem, domain, language, regions, fixtures, objects, interest, init, goal, source, sedino)


def parse_file(path: str | os.PathLike) -> Task:
    """The task of a `.bddl` file (LIBERO's or a user's)."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise SedinoError(f"cannot read BDDL file {path!r}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise SedinoError(f"{path}: not a UTF-8 text file; expected a BDDL task file") from None
    return parse(text, source=path)
