"""The BDDL reader against LIBERO's own files: every bundled file parses, a hand-read task's fields, errors
that name the line, and the four suites' instructions against LIBERO's benchmark (tests/libero_benchmark.py,
restated from LIBERO's source)."""

from __future__ import annotations

import math

import pytest
from libero_benchmark import LIBERO_TASK_MAP, grab_language_from_filename

from sedino_jax.errors import SedinoError
from sedino_jax.sim import bddl, libero

GOAL_FILE = libero.BDDL_ROOT / "libero_goal" / "open_the_top_drawer_and_put_the_bowl_inside.bddl"


def test_all_130_files_parse():
    files = sorted(libero.BDDL_ROOT.glob("*/*.bddl"))
    assert len(files) == 130
    counts = {s: len(libero.task_files(s)) for s in libero.LIBERO_SUITES}
    assert counts == {
        "libero_spatial": 10,
        "libero_object": 10,
        "libero_goal": 10,
        "libero_10": 10,
        "libero_90": 90,
    }
    for path in files:
        task = bddl.parse_file(path)
        assert task.goal and task.init and task.language
        assert all(p.name in bddl.PREDICATES for p in task.goal + task.init)
    assert (libero.BDDL_ROOT / "LICENSE-LIBERO").read_text().startswith("MIT License")


def test_hand_read_task():
    """Fields read by eye from the file."""
    t = bddl.parse_file(GOAL_FILE)
    assert t.problem == "LIBERO_Tabletop_Manipulation" and t.domain == "robosuite"
    assert t.language == "Open the top layer of the drawer and put the bowl inside"
    plate = t.regions["main_table_plate_region"]
    assert (plate.local, plate.target) == ("plate_region", "main_table")
    assert plate.ranges == ((0.04, -0.03, 0.060000000000000005, -0.01),) and plate.yaw_rotation == ()
    cabinet = t.regions["main_table_cabinet_region"]
    assert cabinet.ranges == ((0.02, -0.25, 0.04, -0.23),)
    assert cabinet.yaw_rotation == ((math.pi, math.pi),)
    top = t.regions["wooden_cabinet_1_top_region"]
    assert (top.target, top.ranges) == ("wooden_cabinet_1", ())
    assert "wine_rack_1_top_region" in t.regions  # same local name, other target
    assert len(t.regions) == 16
    assert t.fixtures == {
        "main_table": "table",
        "wooden_cabinet_1": "wooden_cabinet",
        "flat_stove_1": "flat_stove",
        "wine_rack_1": "wine_rack",
    }
    assert t.objects == {
        "akita_black_bowl_1": "akita_black_bowl",
        "cream_cheese_1": "cream_cheese",
        "wine_bottle_1": "wine_bottle",
        "plate_1": "plate",
    }
    assert t.obj_of_interest == ("akita_black_bowl_1", "wooden_cabinet_1_top_region")
    assert len(t.init) == 7
    assert (t.init[0].name, t.init[0].args) == ("on", ("wine_bottle_1", "main_table_wine_bottle_region"))
    assert [(p.name, p.args) for p in t.goal] == [
        ("in", ("akita_black_bowl_1", "wooden_cabinet_1_top_region"))
    ]
    assert t.goal[0].line == 125


def test_two_predicate_goal():
    path = libero.BDDL_ROOT / "libero_10" / "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl"
    t = bddl.parse_file(path)
    assert [(p.name, p.args) for p in t.goal] == [
        ("turnon", ("flat_stove_1",)),
        ("on", ("moka_pot_1", "flat_stove_1_cook_region")),
    ]
    assert t.regions["kitchen_table_moka_pot_init_region"].yaw_rotation == ((0.0, 0.0),)


def test_instructions_are_liberos_benchmark_language():
    """LIBERO's benchmark builds each task's language from its file name, in its own task order."""
    for suite in libero.LIBERO_SUITES:
        expected = [grab_language_from_filename(stem + ".bddl") for stem in LIBERO_TASK_MAP[suite]]
        assert libero.instructions(suite) == expected, suite
    assert libero.instructions("libero_goal")[0] == "open the middle drawer of the cabinet"
    # the file's :language line is another text (not only in case) in 25 of the 40 tasks of the four suites
    differ = sum(
        t.language.lower() != instruction
        for suite in libero.LIBERO_SUITES[:4]
        for t, instruction in zip(libero.suite_tasks(suite), libero.instructions(suite), strict=True)
    )
    assert differ == 25


GOOD = GOAL_FILE.read_text()


@pytest.mark.parametrize(
    "old, new, line, expected",
    [
        ("(And (In akita_black_bowl_1", "(And (Inside akita_black_bowl_1", 125, "unknown predicate 'Inside'"),
        ("(On plate_1 main_table_plate_region)", "(On plate_1)", 117, "takes 2 argument"),
        (
            "(On plate_1 main_table_plate_region)",
            "(On plate_1 main_table_sink_region)",
            117,
            "'main_table_sink_region'",
        ),
        (
            "(0.04 -0.03 0.060000000000000005 -0.01)",
            "(0.04 -0.03 abc -0.01)",
            8,
            "expected a number, got 'abc'",
        ),
        ("(0.04 -0.03 0.060000000000000005 -0.01)", "(0.04 -0.03 0.06)", 8, "list of 4 numbers"),
        ("    plate_1 - plate\n", "    plate_1 plate\n", 106, "has no category"),
        (
            "(:target wooden_cabinet_1)\n      )\n      (middle_region",
            "(:target wooden_cabinet_1)\n      \n      (middle_region",
            4,
            "unclosed '('",
        ),
    ],
)
def test_malformed_text_names_file_line_and_expectation(old, new, line, expected):
    assert GOOD.count(old) >= 1
    text = GOOD.replace(old, new, 1)
    with pytest.raises(SedinoError) as err:
        bddl.parse(text, source="mine.bddl")
    message = str(err.value)
    assert message.startswith(f"mine.bddl:{line}: "), message
    assert expected in message, message


def test_missing_section_and_unreadable_file(tmp_path):
    text = GOOD.replace("(:goal", "(:target_goal")
    with pytest.raises(SedinoError, match=r"unknown section ':target_goal'"):
        bddl.parse(text)
    cut = GOOD[: GOOD.index("  (:goal")] + ")\n"
    with pytest.raises(SedinoError, match=r"missing section \(:goal"):
        bddl.parse(cut)
    with pytest.raises(SedinoError, match="cannot read BDDL file"):
        bddl.parse_file(tmp_path / "none.bddl")


def test_a_users_file_loads_the_same_way(tmp_path):
    path = tmp_path / "my_task.bddl"
    path.write_text(
        "; a comment\n(define (problem Mine)\n (:domain robosuite)\n (:language put the bowl on the plate)\n"
        " (:regions (bowl_region (:target main_table) (:ranges ((-0.1 -0.1 0.0 0.0)))))\n"
        " (:fixtures main_table - table)\n (:objects bowl_1 - akita_black_bowl plate_1 - plate)\n"
        " (:init (On bowl_1 main_table_bowl_region))\n (:goal (On bowl_1\n plate_1)))\n"
    )
    t = bddl.parse_file(path)
    assert t.objects == {"bowl_1": "akita_black_bowl", "plate_1": "plate"}
    assert [(p.name, p.args, p.line) for p in t.goal] == [("on", ("bowl_1", "plate_1"), 9)]
    assert bddl.instruction_from_filename(path.name) == "my task"
    assert t.regions["main_table_bowl_region"].ranges == ((-0.1, -0.1, 0.0, 0.0),)
