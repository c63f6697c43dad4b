"""Prompt ensembles against a hand computation: each templated text encoded alone, averaged in numpy."""

from __future__ import annotations

import numpy as np
import pytest

from sedino_jax.errors import SedinoError
from sedino_jax.towers.clip import ClipConfig, ClipModel, ClipTextConfig, ClipVisionConfig, init_params
from sedino_jax.towers.prompts import (
    IMAGENET_TEMPLATES,
    TALK2DINO_TEMPLATES,
    class_text_embeddings,
    load_class_names,
    parse_class_names,
)


@pytest.fixture(scope="module")
def model() -> ClipModel:
    config = ClipConfig(
        text=ClipTextConfig(width=64, mlp_dim=128, depth=1, num_heads=2, eos_token_id=49407),
        vision=ClipVisionConfig(image_size=16, patch_size=8, width=32, mlp_dim=64, depth=1, num_heads=2),
        projection_dim=24,
    )
    return ClipModel(config, init_params(config, 0), max_batch=64)


def test_template_sets():
    assert len(IMAGENET_TEMPLATES) == 80 and len(set(IMAGENET_TEMPLATES)) == 80
    assert len(TALK2DINO_TEMPLATES) == 7 and len(set(TALK2DINO_TEMPLATES)) == 7
    assert all(t.count("{}") == 1 for t in IMAGENET_TEMPLATES + TALK2DINO_TEMPLATES)
    assert IMAGENET_TEMPLATES[0] == "a bad photo of a {}." and TALK2DINO_TEMPLATES[0] == "itap of a {}."


def test_class_embeddings_equal_hand_computation(model):
    classes = ["cat", ["dog", "puppy", "hound"], "aeroplane; airplane"]
    out = class_text_embeddings(model, classes, TALK2DINO_TEMPLATES)
    assert out.embeddings.shape == (3, 3, 24) and out.embeddings.dtype == np.float32
    assert out.mask.tolist() == [[True, False, False], [True, True, True], [True, True, False]]
    assert out.synonyms == [["cat"], ["dog", "puppy", "hound"], ["aeroplane", "airplane"]]

    def by_hand(name):
        rows = [np.asarray(model.encode_text([t.format(name)]))[0] for t in TALK2DINO_TEMPLATES]
        return np.mean(rows, axis=0)

    for c, names in enumerate(out.synonyms):
        for s in range(3):
            expected = by_hand(names[s] if s < len(names) else names[0])  # padding repeats synonym 0
            np.testing.assert_allclose(out.embeddings[c, s], expected, rtol=1e-5, atol=1e-6)
    # Raw projected features, not normalised.
    assert not np.allclose(np.linalg.norm(out.embeddings, axis=-1), 1.0)


def test_named_template_sets_and_class_file(model, tmp_path):
    path = tmp_path / "cls_voc.txt"
    path.write_text("# VOC\nbackground\naeroplane; airplane  # two names\n\n person ;people \n")
    classes = load_class_names(path)
    assert classes == [["background"], ["aeroplane", "airplane"], ["person", "people"]]
    simple = class_text_embeddings(model, classes, "simple")
    expected = np.asarray(model.encode_text(["a photo of a people."]))[0]
    np.testing.assert_allclose(simple.embeddings[2, 1], expected, rtol=1e-5, atol=1e-6)
    imagenet = class_text_embeddings(model, ["cat"], "imagenet")
    expected = np.asarray(model.encode_text([t.format("cat") for t in IMAGENET_TEMPLATES])).mean(0)
    np.testing.assert_allclose(imagenet.embeddings[0, 0], expected, rtol=1e-5, atol=1e-6)


def test_one_class_name_syntax_for_files_and_flags(tmp_path):
    """`;` between synonyms, `,` or new lines between classes; the same text as a flag and as a file."""
    text = "person; man, bottle\n# a comment line\n\ndining   table;table  # trailing comment\nchair,\tsofa\n"
    expected = [["person", "man"], ["bottle"], ["dining table", "table"], ["chair"], ["sofa"]]
    assert parse_class_names(text) == expected
    (tmp_path / "classes.txt").write_text(text)
    assert load_class_names(tmp_path / "classes.txt") == expected
    assert parse_class_names(["person;man", ["bottle"], "dining table"]) == [["person", "man"], ["bottle"],
                                                                           ["dining table"]]
    assert parse_class_names(expected) == expected  # parsed lists pass through unchanged
    for bad, match in [("", "no class names"), ("# only a comment\n\n", "no class names"),
                       ("cat,,dog", "class 1: empty class name"),
                       ("cat;;kitten", "class 0: empty class name"),
                       ("cat,dog,Cat", "appears twice"), ("cat;dog,dog", "appears twice"),
                       (["cat, dog"], "holds several classes"), ([["cat"], 3], "class 1: expected a name"),
                       (7, "a string or a list")]:
        with pytest.raises(SedinoError, match=match):
            parse_class_names(bad)
    # the prompt ensembles take repeated names (they only repeat embeddings)
    assert parse_class_names(["cat", "cat"], unique=False) == [["cat"], ["cat"]]


@pytest.mark.parametrize(
    ("classes", "templates", "match"),
    [
        ([], TALK2DINO_TEMPLATES, "no class names"),
        (["cat", ""], TALK2DINO_TEMPLATES, "class 1: empty class name"),
        (["cat", 3], TALK2DINO_TEMPLATES, "class 1: expected a name"),
        (["cat"], ["a photo"], "one '{}' placeholder"),
        (["cat"], [], "no prompt templates"),
    ],
)
def test_bad_prompt_inputs(model, classes, templates, match):
    with pytest.raises(SedinoError, match=match):
        class_text_embeddings(model, classes, templates)
