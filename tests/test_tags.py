"""Instruction -> tags on a corpus of robot instructions, and `sedino tags --json`."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sedino_jax.cli import main as sedino_main
from sedino_jax.encoder.lexicon import verb_lemma
from sedino_jax.encoder.tags import extract_tags, spacy_available, tag_words
from sedino_jax.errors import SedinoError

CORPUS = [
    # pick / put / place, relations, drawers
    ("put the black bowl in the bottom drawer of the cabinet and close it",
     ["black bowl", "bottom drawer", "cabinet"]),
    ("pick up the alphabet soup and place it in the basket", ["alphabet soup", "basket"]),
    ("place the green cup on the left of the tray", ["green cup", "tray"]),
    ("pick up the red block between the blue plate and the wooden box",
     ["red block", "blue plate", "wooden box"]),
    ("put the spoon in the top drawer of the dresser", ["spoon", "top drawer", "dresser"]),
    ("put the teapot on top of the shelf", ["teapot", "shelf"]),
    ("move the jar to the right of the sink", ["jar", "sink"]),
    ("place the apple in front of the toaster", ["apple", "toaster"]),
    ("set the fork next to the napkin", ["fork", "napkin"]),
    ("put the sponge close to the faucet", ["sponge", "faucet"]),
    ("drop the carrot into the steel pot", ["carrot", "steel pot"]),
    # open / close / turn on / push, particles
    ("open the lower cabinet door", ["lower cabinet door"]),
    ("close the oven", ["oven"]),
    ("turn on the desk lamp and put the notebook under it", ["desk lamp", "notebook"]),
    ("turn the radio off", ["radio"]),
    ("push the toy truck to the back of the table", ["toy truck", "table"]),
    ("switch off the kitchen light", ["kitchen light"]),
    ("knock the paper cup over", ["paper cup"]),
    # coordination, possessives, unicode apostrophes
    ("put both the soda can and the juice box in the crate", ["soda can", "juice box", "crate"]),
    ("stack the mug and the saucer on the tray", ["mug", "saucer", "tray"]),
    ("put the orange and purple sock in the hamper", ["orange and purple sock", "hamper"]),
    ("open the fridge’s bottom shelf", ["fridge", "bottom shelf"]),
    ("grab the doll's hat", ["doll", "hat"]),
    ("take the book off the shelf and then put it on the armchair", ["book", "shelf", "armchair"]),
    ("pick up the whisk, then drop it in the mixing bowl", ["whisk", "mixing bowl"]),
    # verbs the lexicon does not list, inflections, questions, politeness
    ("nudge the salt shaker toward the pepper grinder", ["salt shaker", "pepper grinder"]),
    ("Please carefully lift the glass vase", ["glass vase"]),
    ("can you hand me the tape measure?", ["tape measure"]),
    ("the arm picks up the sponge and places it in the bucket", ["arm", "sponge", "bucket"]),
    ("pick the soup can up and put it in the bin", ["soup can", "bin"]),
    ("remove a slice of bread from the bag", ["slice", "bread", "bag"]),
    ("Stacking the red cups", ["red cups"]),
    ("pick up the marker closest to the robot", ["marker", "robot"]),
    ("leave the lid open and rotate the jar 90 degrees", ["lid", "jar"]),
    ("lift the green block lying on the tray", ["green block", "tray"]),
    ("grab the spoon resting in the mixing bowl", ["spoon", "mixing bowl"]),
    # duplicates collapse, relational-only phrases drop
    ("move the bowl on the left next to the bowl on the right", ["bowl"]),
    ("fold the towel from bottom left to top right", ["towel"]),
]


@pytest.mark.parametrize("instruction,expected", CORPUS)
def test_corpus(instruction, expected):
    assert extract_tags(instruction) == expected


def test_no_noun_gives_the_instruction_itself():
    assert extract_tags("  turn   left ") == ["turn left"]
    assert extract_tags("open it") == ["open it"]


def test_empty_instruction_is_an_error():
    for bad in ("", "   ", "\n"):
        with pytest.raises(SedinoError, match="empty instruction"):
            extract_tags(bad)


def test_verbs_dropped_and_nouns_kept_by_position():
    classes = dict(tag_words("open the open box"))
    assert tag_words("open the open box")[0] == ("open", "verb")
    assert tag_words("open the open box")[2] == ("open", "content")
    assert classes["box"] == "content"
    assert verb_lemma("placing") == "place" and verb_lemma("dropped") == "drop"
    assert verb_lemma("putting") == "put" and verb_lemma("carries") == "carry"
    assert verb_lemma("drawer") is None and verb_lemma("pudding") is None


def test_tags_cli_prints_one_json_list_per_instruction(capsys):
    rc = sedino_main(["tags", "--json", "open the top drawer of the cabinet", "turn left",
                      "put the cup’s lid on the kettle"])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [json.loads(line) for line in lines] == [["top drawer", "cabinet"], ["turn left"],
                                                     ["cup", "lid", "kettle"]]


def test_tags_cli_empty_instruction_is_a_clean_error():
    proc = subprocess.run([sys.executable, "-m", "sedino_jax.cli", "tags", "--json", " "],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "empty instruction" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.skipif(not spacy_available(), reason="spaCy with an English model is not installed")
def test_spacy_backend():
    instruction = "put the black bowl in the bottom drawer of the cabinet and close it"
    tags = extract_tags(instruction, backend="spacy")
    assert tags == ["black bowl", "bottom drawer", "cabinet"]


@pytest.mark.parametrize(
    "instruction, expected",
    [
        ("put the Schüssel on the plate", ["schüssel", "plate"]),  # a non-ASCII letter inside a word
        ("pick up the 碗 and put it in the basket", ["碗", "basket"]),  # a Chinese word in English text
        ("place the crème brûlée box on the shelf", ["crème brûlée box", "shelf"]),
    ],
)
def test_unicode_letters_stay_inside_words(instruction, expected):
    assert extract_tags(instruction) == expected


@pytest.mark.parametrize("instruction", ["把红色的碗放在盘子上", "Stelle die rote Schüssel auf den Teller"])
def test_non_english_instruction_is_kept_whole(instruction):
    assert extract_tags(instruction) == [instruction]
