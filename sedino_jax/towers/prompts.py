"""Prompt ensembles: class names -> CLIP text embeddings averaged over templates.

`IMAGENET_TEMPLATES`: the 80 templates of OpenAI's ImageNet zero-shot notebook (the SCLIP / NACLIP /
ProxyCLIP segmentation family uses them). `TALK2DINO_TEMPLATES`: the 7 Talk2DINO evaluates with (its
`subset` template set, TCL's `sub_imagenet_template`). Note it reads "a bad photo of a {}." where the
7-template subset in OpenAI's notebook reads "a bad photo of the {}.".

A class name's embedding is the mean over templates of the raw projected CLIP text features
(`encode_text`, un-normalised), as Talk2DINO's `build_text_embedding` does; normalising (before or after
an aligner) is left to the caller. A class may have several synonyms: each synonym keeps its own
embedding, with a mask, so a caller can take the max of its scores over a class's synonyms.

Class names have one syntax, for files and command-line flags alike (`parse_class_names`): `;` between the
synonyms of one class, `,` or a new line between classes; blank lines and `#` comments are skipped:

    # VOC, a few classes
    aeroplane; airplane
    person; people, bottle
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from sedino_jax.errors import SedinoError

IMAGENET_TEMPLATES: tuple[str, ...] = (
    "a bad photo of a {}.",
    "a photo of many {}.",
    "a sculpture of a {}.",
    "a photo of the hard to see {}.",
    "a low resolution photo of the {}.",
    "a rendering of a {}.",
    "graffiti of a {}.",
    "a bad photo of the {}.",
    "a cropped photo of the {}.",
    "a tattoo of a {}.",
    "the embroidered {}.",
    "a photo of a hard to see {}.",
    "a bright photo of a {}.",
    "a photo of a clean {}.",
    "a photo of a dirty {}.",
    "a dark photo of the {}.",
    "a drawing of a {}.",
    "a photo of my {}.",
    "the plastic {}.",
    "a photo of the cool {}.",
    "a close-up photo of a {}.",
    "a black and white photo of the {}.",
    "a painting of the {}.",
    "a painting of a {}.",
    "a pixelated photo of the {}.",
    "a sculpture of the {}.",
    "a bright photo of the {}.",
    "a cropped photo of a {}.",
    "a plastic {}.",
    "a photo of the dirty {}.",
    "a jpeg corrupted photo of a {}.",
    "a blurry photo of the {}.",
    "a photo of the {}.",
    "a good photo of the {}.",
    "a rendering of the {}.",
    "a {} in a video game.",
    "a photo of one {}.",
    "a doodle of a {}.",
    "a close-up photo of the {}.",
    "a photo of a {}.",
    "the origami {}.",
    "the {} in a video game.",
    "a sketch of a {}.",
    "a doodle of the {}.",
    "a origami {}.",
    "a low resolution photo of a {}.",
    "the toy {}.",
    "a rendition of the {}.",
    "a photo of the clean {}.",
    "a photo of a large {}.",
    "a rendition of a {}.",
    "a photo of a nice {}.",
    "a photo of a weird {}.",
    "a blurry photo of a {}.",
    "a cartoon {}.",
    "art of a {}.",
    "a sketch of the {}.",
    "a embroidered {}.",
    "a pixelated photo of a {}.",
    "itap of the {}.",
    "a jpeg corrupted photo of the {}.",
    "a good photo of a {}.",
    "a plushie {}.",
    "a photo of the nice {}.",
    "a photo of the small {}.",
    "a photo of the weird {}.",
    "the cartoon {}.",
    "art of the {}.",
    "a drawing of the {}.",
    "a photo of the large {}.",
    "a black and white photo of a {}.",
    "the plushie {}.",
    "a dark photo of a {}.",
    "itap of a {}.",
    "graffiti of the {}.",
    "a toy {}.",
    "itap of my {}.",
    "a photo of a cool {}.",
    "a photo of a small {}.",
    "a tattoo of the {}.",
)

TALK2DINO_TEMPLATES: tuple[str, ...] = (
    "itap of a {}.",
    "a bad photo of a {}.",
    "a origami {}.",
    "a photo of the large {}.",
    "a {} in a video game.",
    "art of the {}.",
    "a photo of the small {}.",
)

TEMPLATE_SETS = {
    "imagenet": IMAGENET_TEMPLATES,
    "talk2dino": TALK2DINO_TEMPLATES,
    "simple": ("a photo of a {}.",),
}


class ClassTextEmbeddings(NamedTuple):
    """embeddings float32 (C, S, P): template-mean CLIP features per class and synonym (un-normalised);
    mask bool (C, S): which synonym slots are real (padding slots repeat the class's first synonym, so a
    max over S is right even without the mask); synonyms: the names per class."""

    embeddings: np.ndarray
    mask: np.ndarray
    synonyms: list[list[str]]


def _clean(name: str) -> str:
    return " ".join(name.split())  # inner runs of whitespace -> one space


def _synonyms(entry: Any, index: int) -> list[str]:
    """One class from a list: "name", "syn1; syn2" or a list of synonyms -> cleaned synonyms."""
    if isinstance(entry, str):
        if "," in entry or "\n" in entry:
            raise SedinoError(f"class {index}: {entry!r:.80} holds several classes (',' and new lines "
                              "separate classes); in a list give one class per item, synonyms joined by ';'")
        names = entry.split(";")
    elif isinstance(entry, Sequence) and entry and all(isinstance(n, str) for n in entry):
        names = [n for item in entry for n in item.split(";")]
    else:
        raise SedinoError(
            f"class {index}: expected a name, a 'a; b' string or a list of names, got {entry!r:.80}"
        )
    names = [_clean(n) for n in names]
    if any(not n for n in names):
        raise SedinoError(f"class {index}: empty class name in {entry!r:.80}: expected e.g. 'person; man'")
    return names


def parse_class_names(
    classes: str | Sequence[str | Sequence[str]], *, unique: bool = True
) -> list[list[str]]:
    """Class names -> the synonyms of each class, in order.

    A string uses the one class-name syntax: `;` between synonyms, `,` or a new line between classes, blank
    lines and `#` comments (to the end of a line) skipped: "person; man, bottle" -> [["person", "man"],
    ["bottle"]]. A list holds one class per item: a name, a "syn1; syn2" string or a list of synonyms.
    Whitespace inside a name is collapsed. SedinoError on no class, an empty name (e.g. "cat,,dog") or,
    with `unique`, a name given twice (case-insensitively), which would make labels ambiguous.
    """
    if isinstance(classes, str):
        lines = (line.split("#", 1)[0] for line in classes.splitlines())
        items: list[Any] = [item for line in lines if line.strip() for item in line.split(",")]
    elif isinstance(classes, Sequence):
        items = list(classes)
    else:
        raise SedinoError(f"class names must be a string or a list, got {type(classes).__name__}")
    parsed = [_synonyms(entry, i) for i, entry in enumerate(items)]
    if not parsed:
        raise SedinoError("no class names given: expected e.g. 'person; man, bottle, chair'")
    seen: dict[str, int] = {}
    for i, names in enumerate(parsed if unique else []):
        for name in names:
            key = name.lower()
            if key in seen:
                raise SedinoError(f"class name {name!r} appears twice (classes {seen[key]} and {i}): give "
                                  "each name once; synonyms of one class go together as 'a; b'")
            seen[key] = i
    return parsed


def load_class_names(path: str | os.PathLike) -> list[list[str]]:
    """A class-name file (`parse_class_names`' syntax, usually one class per line) -> synonyms per class."""
    with open(path, "rb") as f:
        data = f.read()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise SedinoError(f"{path} is not a UTF-8 text file (byte {error.start}); expected class names, "
                          "one class per line") from None
    if "\x00" in text:
        raise SedinoError(f"{path} holds NUL bytes (a binary file?); expected class names, one per line")
    return parse_class_names(text)


def _check_templates(templates: Sequence[str]) -> list[str]:
    if isinstance(templates, str):
        if templates in TEMPLATE_SETS:
            return list(TEMPLATE_SETS[templates])
        templates = [templates]
    templates = list(templates)
    if not templates:
        raise SedinoError("no prompt templates given")
    for template in templates:
        if not isinstance(template, str) or template.count("{}") != 1:
            raise SedinoError(
                f"a prompt template must be a string with one '{{}}' placeholder, got {template!r}"
            )
    return templates


def class_text_embeddings(
    clip_model, classes: Sequence[str | Sequence[str]], templates: Sequence[str] | str = TALK2DINO_TEMPLATES
) -> ClassTextEmbeddings:
    """Template-ensembled CLIP text embeddings of `classes` (see the module docstring).

    clip_model: anything with `encode_text(list[str]) -> (N, P)` (a `ClipModel`). templates: a sequence
    of "{}" templates or a set name ("imagenet", "talk2dino", "simple").
    """
    templates = _check_templates(templates)
    synonyms = parse_class_names(classes, unique=False)  # repeated names only repeat embeddings here
    unique = list(dict.fromkeys(name for names in synonyms for name in names))
    texts = [template.format(name) for name in unique for template in templates]
    features = np.asarray(clip_model.encode_text(texts), np.float32)  # (U * T, P)
    per_name = features.reshape(len(unique), len(templates), -1).mean(axis=1)  # (U, P)
    row = {name: i for i, name in enumerate(unique)}
    width = max(len(names) for names in synonyms)
    embeddings = np.empty((len(synonyms), width, per_name.shape[-1]), np.float32)  # (C, S, P)
    mask = np.zeros((len(synonyms), width), bool)  # (C, S)
    for c, names in enumerate(synonyms):
        padded = names + [names[0]] * (width - len(names))
        embeddings[c] = per_name[[row[n] for n in padded]]
        mask[c, : len(names)] = True
    return ClassTextEmbeddings(embeddings, mask, synonyms)
