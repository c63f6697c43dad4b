"""What the renderer's segmentation of a LIBERO suite means, without building its MJX model: the object ids
(one per object and fixture instance, in `libero_env.LiberoEnv.object_names` order) and the classes the
sim segmentation dataset and the aligner's sim captions give them, named by their BDDL categories.

Class 0..2 are the background, the table (every table category and the floor) and the robot; then one
class per category of the suite's instances, in order of first appearance, named with underscores as
spaces ("akita_black_bowl" -> "akita black bowl"): instances of one category share its class.
"""

from __future__ import annotations

import numpy as np

from sedino_jax.sim import libero, libero_scene

# the classes every scene has, with their synonyms (as eval/classnames/sim.txt names them)
SCENE_CLASSES = (("background", "sky"), ("table", "tabletop"), ("robot", "robot arm"))


def category_name(category: str) -> str:
    """A BDDL category as a class name: "akita_black_bowl" -> "akita black bowl"."""
    return category.replace("_", " ")


def instances(suite: str) -> tuple[tuple[str, str], ...]:
    """(instance, category) of every object then every fixture of the suite (tables excluded), the order
    in which the env numbers them after background, table and robot."""
    sc = libero_scene.suite_scene(suite)
    return sc.objects + sc.fixtures


def object_names(suite: str) -> tuple[str, ...]:
    """The renderer's object ids: id i is this tuple's entry i (= LiberoEnv.object_names)."""
    return ("background", "table", "robot") + tuple(name for name, _ in instances(suite))


def vocabulary(suite: str) -> tuple[tuple[str, ...], list[list[str]], np.ndarray]:
    """(object names, class names as synonym lists, (objects,) uint8 object id -> class label)."""
    libero.check_suite(suite)
    classes = [list(names) for names in SCENE_CLASSES]
    lut = [0, 1, 2]
    for _, cat in instances(suite):
        name = category_name(cat)
        if [name] not in classes:
            classes.append([name])
        lut.append(classes.index([name]))
    return object_names(suite), classes, np.asarray(lut, np.uint8)


def caption(name: str) -> str:
    """A class name as a caption's noun phrase: "a plate", "an akita black bowl", "cookies" (a plural)."""
    if name.endswith("s") and not name.endswith("ss"):
        return name
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


def captions(suite: str) -> dict[str, str]:
    """{instance: caption} of every object and fixture instance of the suite, by its category."""
    return {name: caption(category_name(cat)) for name, cat in instances(suite)}
