"""LIBERO's task suites, read from the bundled BDDL files (sim/bddl_files/, MIT, LIBERO's own): their task
order, the instruction LIBERO's benchmark prompts with, and their step limits.

The order of each suite is the one LIBERO's benchmark module lists (its task order 0); `libero_90` is in
file-name order. A task's instruction is built from its file name (`bddl.instruction_from_filename`), as
LIBERO's benchmark does; the file's own `:language` line is `task.language`.
"""

from __future__ import annotations

import functools
from pathlib import Path

from sedino_jax.errors import SedinoError
from sedino_jax.sim import bddl

BDDL_ROOT = Path(__file__).resolve().parent / "bddl_files"
LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
# Episode step limits of LIBERO's evaluation (libero_90 as libero_10's, the longest)
MAX_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 520,
}

# LIBERO's benchmark order (libero/libero/benchmark/libero_suite_task_map.py), file stems
TASK_ORDER = {
    "libero_spatial": (
        "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate",
    ),
    "libero_object": (
        "pick_up_the_alphabet_soup_and_place_it_in_the_basket",
        "pick_up_the_cream_cheese_and_place_it_in_the_basket",
        "pick_up_the_salad_dressing_and_place_it_in_the_basket",
        "pick_up_the_bbq_sauce_and_place_it_in_the_basket",
        "pick_up_the_ketchup_and_place_it_in_the_basket",
        "pick_up_the_tomato_sauce_and_place_it_in_the_basket",
        "pick_up_the_butter_and_place_it_in_the_basket",
        "pick_up_the_milk_and_place_it_in_the_basket",
        "pick_up_the_chocolate_pudding_and_place_it_in_the_basket",
        "pick_up_the_orange_juice_and_place_it_in_the_basket",
    ),
    "libero_goal": (
        "open_the_middle_drawer_of_the_cabinet",
        "put_the_bowl_on_the_stove",
        "put_the_wine_bottle_on_top_of_the_cabinet",
        "open_the_top_drawer_and_put_the_bowl_inside",
        "put_the_bowl_on_top_of_the_cabinet",
        "push_the_plate_to_the_front_of_the_stove",
        "put_the_cream_cheese_in_the_bowl",
        "turn_on_the_stove",
        "put_the_bowl_on_the_plate",
        "put_the_wine_bottle_on_the_rack",
    ),
    "libero_10": (
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
        "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
        "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
        "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
        "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
        "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
        "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
        "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
        "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
    ),
}


def check_suite(suite: str) -> None:
    if suite not in LIBERO_SUITES:
        raise SedinoError(f"unknown LIBERO suite {suite!r}; expected one of {', '.join(LIBERO_SUITES)}")


def task_files(suite: str) -> list[Path]:
    """The suite's BDDL files in LIBERO's benchmark order."""
    check_suite(suite)
    folder = BDDL_ROOT / suite
    if suite == "libero_90":
        return sorted(folder.glob("*.bddl"))
    return [folder / f"{stem}.bddl" for stem in TASK_ORDER[suite]]


@functools.lru_cache(maxsize=8)
def suite_tasks(suite: str) -> tuple[bddl.Task, ...]:
    """The parsed tasks of a suite, in LIBERO's order."""
    return tuple(bddl.parse_file(path) for path in task_files(suite))


def instructions(suite: str) -> list[str]:
    """The instruction of each task, as LIBERO's benchmark builds it from the file name."""
    return [bddl.instruction_from_filename(path.name) for path in task_files(suite)]


def goal_text(task: bddl.Task) -> str:
    """The goal as written in BDDL, e.g. "(And (open wooden_cabinet_1_middle_region))"."""
    return "(And " + " ".join(str(p) for p in task.goal) + ")"
