"""The four hand-written suites as BDDL files (sim/bddl_files/sedino/): each file parses with the reader,
its instruction and name are the ones written out here, its spots are the table grid written out here, and
the arrays the env gets (`tasks.suite_tables`) carry what the files say. The grid, the jitter and the
hand-read tasks below are restated from the suites' design, not read from the package."""

from __future__ import annotations

import numpy as np
import pytest

from sedino_jax.errors import SedinoError
from sedino_jax.sim import bddl, libero, tasks

ROOT = libero.BDDL_ROOT / "sedino"
GRID = {
    f"{r}{c}": (x, y)
    for r, x in zip("nmf", (-0.24, -0.11, 0.02), strict=True)
    for c, y in zip("abcde", (-0.26, -0.13, 0.0, 0.13, 0.26), strict=True)
}  # n(ear) m(iddle) f(ar) rows along x, columns a..e along y (the robot's left is +y)
JITTER, YAW = 0.015, 0.35
BASKET, CABINET = (0.17, -0.19), (0.19, 0.2)

_BOWL = "pick up the black bowl {} and place it on the plate"
_OBJECT = "pick up the {} and place it in the basket"
INSTRUCTIONS = {
    "spatial": [
        _BOWL.format(r)
        for r in (
            "between the plate and the mug",
            "next to the red box",
            "at the table centre",
            "next to the mug",
            "on the left side of the table",
            "on the right side of the table",
            "next to the cabinet",
            "next to the basket",
            "between the red box and the yellow box",
            "closest to the robot",
        )
    ],
    "object": [
        _OBJECT.format(o)
        for o in (
            "red box", "green box", "blue box", "yellow box", "white mug",
            "orange mug", "black bowl", "pink bowl", "purple box", "grey bowl",
        )
    ],
    "goal": [
        "open the drawer of the cabinet",
        "close the drawer of the cabinet",
        "put the black bowl on the plate",
        "put the black bowl in the basket",
        "put the red box in the basket",
        "put the red box on the plate",
        "put the yellow mug on the plate",
        "put the yellow mug in the basket",
        "put the blue box on the plate",
        "put the white bowl to the right of the plate",
    ],
    "long": [
        "put both the red box and the blue box in the basket",
        "put the black bowl on the plate and put the red box in the basket",
        "open the drawer of the cabinet and put the yellow mug on the plate",
        "close the drawer of the cabinet and put the black bowl in the basket",
        "put both the black bowl and the yellow mug in the basket",
        "put the yellow mug on the plate and put the blue box in the basket",
        "put the red box on the plate and close the drawer of the cabinet",
        "open the drawer of the cabinet and put the blue box in the basket",
        "put the white bowl on the plate and put the yellow mug in the basket",
        "put the red box in the basket and put the black bowl to the left of the plate",
    ],
}


@pytest.mark.parametrize("suite", tasks.SUITES)
def test_files_parse_with_the_written_instructions_in_order(suite):
    files = sorted((ROOT / suite).glob("*.bddl"))
    assert [f.name for f in files] == [
        f"{k:02d}_{text.replace(' ', '_')}.bddl" for k, text in enumerate(INSTRUCTIONS[suite])
    ]
    for path, text in zip(files, INSTRUCTIONS[suite], strict=True):
        t = bddl.parse_file(path)
        assert t.language == text and t.domain == "sedino_tabletop" and t.sedino is not None
    assert [t.instruction for t in tasks.suite_tasks(suite)] == INSTRUCTIONS[suite]


def test_libero_files_have_no_sedino_section_and_the_suites_are_not_among_them():
    libero_files = sorted(libero.BDDL_ROOT.glob("*/*.bddl"))
    assert len(libero_files) == 130 and not any(p.is_relative_to(ROOT) for p in libero_files)
    assert all(bddl.parse_file(p).sedino is None for p in libero_files)


def _centre(rng):
    x0, y0, x1, y1 = rng
    return ((x0 + x1) / 2, (y0 + y1) / 2), ((x1 - x0) / 2, (y1 - y0) / 2)


@pytest.mark.parametrize("suite", tasks.SUITES)
def test_init_regions_are_the_grid_and_the_tables_place_objects_there(suite):
    names = (*tasks.SLOTS, *tasks.RECEPTACLES)
    positions = np.asarray(tasks.suite_tables(suite).positions)  # (T, 8, 2)
    for k, path in enumerate(tasks.task_files(suite)):
        t = bddl.parse_file(path)
        placed = {p.args[0]: t.regions[p.args[1]] for p in t.init}
        assert set(placed) == set(names)
        for i, name in enumerate(names):
            region = placed[name]
            assert region.target == "main_table" and len(region.ranges) == 1, (path.name, name)
            centre, half = _centre(region.ranges[0])
            if region.local.startswith("spot_"):
                expected = GRID[region.local[len("spot_") : -len("_region")]]
            else:
                expected = {"basket": BASKET, "cabinet": CABINET}[name]
            assert centre == pytest.approx(expected, abs=1e-9), (path.name, name)
            assert half == pytest.approx((0.0, 0.0) if name == "cabinet" else (JITTER, JITTER), abs=1e-9)
            assert region.yaw_rotation == (((-YAW, YAW),) if name in tasks.SLOTS else ())
            np.testing.assert_allclose(positions[k, i], expected, atol=1e-7, err_msg=f"{path.name} {name}")


def test_hand_read_tasks_reach_the_tables():
    """Fields read by eye from four files, against what the env's arrays hold."""
    spatial = tasks.suite_tables("spatial")
    # spatial 00: bowl_1 mc, bowl_2 fa, mug fc, box_1 ne, box_2 ma, plate nc; the bowl onto the plate's square
    expected = [GRID[s] for s in ("mc", "fa", "fc", "ne", "ma", "nc")] + [BASKET, CABINET]
    np.testing.assert_allclose(np.asarray(spatial.positions[0]), expected, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(spatial.goal_kind[0]), [tasks.PLACE, tasks.NONE])
    np.testing.assert_allclose(np.asarray(spatial.goal_half[0, 0]), (0.05, 0.05))
    assert tasks.suite_tasks("spatial")[0].colours == {
        "bowl_1": "black", "bowl_2": "black", "mug": "white", "box_1": "red", "box_2": "yellow",
    }
    # goal 09: the white bowl (bowl_2) into a 5 cm square 14 cm to the plate's right (-y); drawer half open
    goal = tasks.suite_tables("goal")
    assert int(goal.goal_obj[9, 0]) == tasks.SLOTS.index("bowl_2") and int(goal.goal_ref[9, 0]) == 0
    np.testing.assert_allclose(np.asarray(goal.goal_offset[9, 0]), (0.0, -0.14), atol=1e-7)
    np.testing.assert_allclose(np.asarray(goal.drawer[9]), (0.06, 0.09), atol=1e-7)
    # long 00: both boxes into the basket, set down 5 cm either side of its centre, 300 steps, shuffled
    long = tasks.suite_tables("long")
    np.testing.assert_allclose(np.asarray(long.goal_place[0]), [(0.0, 0.05), (0.0, -0.05)], atol=1e-7)
    np.testing.assert_allclose(np.asarray(long.goal_half[0]), [(0.075, 0.105)] * 2, atol=1e-7)
    # object 03: the yellow box is box_2, into the basket
    obj = tasks.suite_tasks("object")[3]
    assert obj.colours["box_2"] == "yellow" and obj.goals[0].obj == "box_2" and obj.goals[0].ref == "basket"
    # per suite: which shuffle, the drawer's initial range and the step limits
    for suite, shuffled, drawer, steps in [
        ("spatial", False, (0.0, 0.0), 160),
        ("object", True, (0.0, 0.0), 160),
        ("goal", False, (0.06, 0.09), 160),
        ("long", True, (0.06, 0.09), 300),
    ]:
        tb = tasks.suite_tables(suite)
        assert np.asarray(tb.shuffle).tolist() == [shuffled] * 10, suite
        np.testing.assert_allclose(np.asarray(tb.drawer), [drawer] * 10, atol=1e-7, err_msg=suite)
        assert np.asarray(tb.max_steps).tolist() == [steps] * 10, suite


GOAL_00 = tasks.task_files("goal")[0]


def _edited(tmp_path, old: str, new: str):
    text = GOAL_00.read_text()
    assert text.count(old) == 1, old
    path = tmp_path / GOAL_00.name
    path.write_text(text.replace(old, new))
    return path, text[: text.index(old)].count("\n") + 1  # the line of the edit


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("(:max_steps 160)", "(:max_steps 0)", "expected (:max_steps N) with N a positive integer"),
        ("(:max_steps 160)", "(:steps 160)", "unknown field ':steps'"),
        ("(:drawer (0.06 0.09))", "(:drawer (0.09 0.06))", "has max < min"),
        ("(:drawer (0.06 0.09))", "(:shuffle bowl_1 teapot)", "naming declared objects"),
        ("(Open cabinet_drawer_region)", "(Opened cabinet_drawer_region)", "unknown predicate 'Opened'"),
    ],
)
def test_reader_errors_in_a_suite_file_name_the_line(tmp_path, old, new, message):
    path, line = _edited(tmp_path, old, new)
    with pytest.raises(SedinoError) as e:
        bddl.parse_file(path)
    assert str(e.value).startswith(f"{path}:{line}: ") and message in str(e.value), str(e.value)


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("(-0.125 -0.015 -0.095 0.015)", "(-0.125 -0.015 -0.09 0.015)", "a range of its centre ± 0.015"),
        ("(-0.125 -0.015 -0.095 0.015)", "(-0.125 0.005 -0.095 0.035)", "expected a grid spot of SPOTS"),
        ("(Open cabinet_drawer_region)", "(TurnOn cabinet_drawer_region)", "expected (On|In SLOT"),
        ("mug - yellow_mug", "mug - yellow_bowl", "expected COLOUR_mug"),
        ("(:max_steps 160)", "(:max_steps 160) (:shuffle bowl_1 mug)", "expected (:shuffle bowl_1"),
    ],
)
def test_suite_errors_name_the_file(tmp_path, old, new, message):
    path, _ = _edited(tmp_path, old, new)
    with pytest.raises(SedinoError) as e:
        tasks.read_task(path)
    assert str(e.value).startswith(f"{path}") and message in str(e.value), str(e.value)
