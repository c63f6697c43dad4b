"""`sedino tags`, `sedino encode`, `sedino segment`: the SeDINO encoder from the command line."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    tags = subparsers.add_parser("tags", help="extract the object tags of robot instructions")
    tags.add_argument("instructions", nargs="+", metavar="INSTR", help="one or more instructions")
    tags.add_argument("--json", action="store_true", help="print one JSON list per instruction, one per line")
    tags.add_argument("--backend", choices=("lexicon", "spacy"), default="lexicon",
                      help="lexicon: offline and deterministic (default); spacy: needs an English model")
    tags.set_defaults(func=_tags)
    _register_encode_segment(subparsers)


def _tags(args: argparse.Namespace) -> int:
    import json

    from sedino_jax.encoder.tags import extract_tags

    for instruction in args.instructions:
        tags = extract_tags(instruction, backend=args.backend)
        print(json.dumps(tags, ensure_ascii=False) if args.json else " | ".join(tags))
    return 0


def _add_weights(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dinov2", metavar="CKPT",
                        help="DINOv2 checkpoint (sedino convert dinov2), or any source that command takes "
                             "(default: $SEDINO_HOME/dinov2-b14-reg when installed)")
    parser.add_argument("--clip", metavar="CKPT",
                        help="CLIP checkpoint (sedino convert clip), or any source that command takes "
                             "(default: $SEDINO_HOME/clip-b16 when installed)")
    parser.add_argument("--aligner", metavar="CKPT",
                        help="aligner φ checkpoint (default: $SEDINO_HOME/aligner when installed); without "
                             "one a RANDOM aligner is used (with a warning)")
    parser.add_argument("--act", choices=("gelu", "tanh"), default="gelu",
                        help="activation of the random aligner used without --aligner")
    parser.add_argument("--bf16", action="store_true", help="run the towers in bfloat16")
    add_preset_argument(parser)


def add_preset_argument(parser: argparse.ArgumentParser) -> None:
    """`--preset {default,throughput}`: the DINOv2 compute preset (sedino_jax.towers.dinov2.PRESETS)."""
    parser.add_argument("--preset", choices=("default", "throughput"), default="default",
                        help="DINOv2 compute: default (float32) or throughput (bf16 matmuls and residual "
                             "stream, split q/k/v; for large batches on a GPU)")


def _register_encode_segment(subparsers: argparse._SubParsersAction) -> None:
    encode = subparsers.add_parser(
        "encode", help="encode an image for an instruction: tags, heads, heat maps")
    encode.add_argument("image", metavar="IMAGE")
    encode.add_argument("--instruction", required=True, help="the robot instruction")
    encode.add_argument("--out", metavar="DIR", help="heat-map overlays directory (default: STEM_sedino)")
    encode.add_argument("--size", type=int, default=448, help="image side fed to DINOv2 (multiple of 14)")
    encode.add_argument("--threshold", type=float, default=0.0,
                        help="minimum best-vs-runner-up head margin; below it: unweighted features")
    encode.add_argument("--mode", choices=("embedding", "patch"), default="embedding",
                        help="head similarity: cos(head embedding, tag) or attention-weighted patch cosine")
    encode.add_argument("--max-tags", type=int, default=8)
    _add_max_pixels(encode)
    _add_weights(encode)
    encode.set_defaults(func=_encode)

    seg = subparsers.add_parser("segment", help="open-vocabulary segmentation of an image for class names")
    seg.add_argument("image", metavar="IMAGE")
    group = seg.add_mutually_exclusive_group(required=True)
    group.add_argument("--classes", help="classes separated by ',', synonyms of one class by ';' "
                       "(e.g. 'person;man,bottle')")
    group.add_argument("--classes-file", metavar="FILE",
                       help="a class-name file: the --classes syntax, usually one class per line; "
                       "blank lines and '#' comments skipped")
    seg.add_argument("--out", required=True, metavar="DIR", help="output directory (label and overlay PNGs)")
    seg.add_argument("--size", type=int, default=448, help="window side (multiple of 14)")
    seg.add_argument("--slide", action="store_true", help="slide windows (stride --stride) over the image")
    seg.add_argument("--stride", type=int, help="slide stride (default size/2)")
    seg.add_argument("--activation", choices=("sigmoid", "softmax"), default="sigmoid")
    seg.add_argument("--background", type=float, default=0.55,
                     help="background threshold in activation space (negative: no background class)")
    seg.add_argument("--bg-clean", action="store_true", help="Talk2DINO's background cleaning")
    seg.add_argument("--pamr", action="store_true", help="PAMR refinement (10 iterations)")
    seg.add_argument("--templates", default="talk2dino", help="prompt templates: talk2dino, imagenet, simple")
    _add_max_pixels(seg)
    _add_weights(seg)
    seg.set_defaults(func=_segment)


def _add_max_pixels(parser: argparse.ArgumentParser) -> None:
    # the default is encoder.segmentation.DEFAULT_MAX_PIXELS (written out: parsing imports no jax)
    parser.add_argument("--max-pixels", type=int, default=178_956_970, metavar="N",
                        help="refuse images of more pixels, read from the header before decoding (default "
                        "178956970, Pillow's decompression-bomb limit; 0: no limit)")


def _patch_size(args: argparse.Namespace) -> int:
    """The DINOv2 patch of --dinov2 when it is a checkpoint (read from its config.json), else 14."""
    from sedino_jax.checkpoint import is_checkpoint, load_config

    if is_checkpoint(args.dinov2):
        patch = load_config(args.dinov2).get("patch_size", 14)
        if isinstance(patch, int) and not isinstance(patch, bool) and patch > 0:
            return patch
    return 14


def _check_common(args: argparse.Namespace, patch: int) -> None:
    """Sizes and thresholds, before any image is decoded or tower loaded."""
    from sedino_jax.errors import SedinoError

    if args.size <= 0 or args.size % patch:
        raise SedinoError(f"--size {args.size}: expected a positive multiple of the patch size {patch} "
                          f"(e.g. {32 * patch})")
    if args.max_pixels < 0:
        raise SedinoError(f"--max-pixels {args.max_pixels}: expected a number of pixels >= 0 (0: no limit)")


def _load_encoder(args: argparse.Namespace, **kwargs):
    import warnings

    import jax.numpy as jnp

    from sedino_jax.home import fill_defaults
    from sedino_jax.loading import load_encoder

    fill_defaults(args, required=("dinov2", "clip"))  # installed checkpoints for unset flags
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        encoder = load_encoder(args.dinov2, args.clip, args.aligner, act=args.act, preset=args.preset,
                               dtype=jnp.bfloat16 if args.bf16 else None, **kwargs)
    for warning in caught:
        print(f"sedino {args.command}: warning: {warning.message}", file=sys.stderr)
    return encoder


def _encode(args: argparse.Namespace) -> int:
    import math
    from pathlib import Path

    import numpy as np
    from PIL import Image

    from sedino_jax.encoder.segmentation import heatmap_overlay, load_image
    from sedino_jax.encoder.tags import extract_tags
    from sedino_jax.errors import SedinoError
    from sedino_jax.io import check_writable, safe_filename

    patch = _patch_size(args)
    _check_common(args, patch)
    if not math.isfinite(args.threshold):
        raise SedinoError(f"--threshold {args.threshold}: expected a finite head margin (e.g. 0.0)")
    if args.max_tags <= 0:
        raise SedinoError(f"--max-tags {args.max_tags}: expected a positive number of tags")
    out_dir = check_writable(args.out or f"{Path(args.image).stem}_sedino", "--out", directory=True)
    # decoded at the scale --size needs: a giant image costs memory for the size asked, not its own
    image = load_image(args.image, min_side=patch, need=args.size, max_pixels=args.max_pixels or None)
    extract_tags(args.instruction)  # a bad instruction fails before the towers load
    encoder = _load_encoder(args, image_size=args.size, threshold=args.threshold, mode=args.mode,
                            max_tags=args.max_tags)
    out = encoder(image[None], [args.instruction])
    out_dir.mkdir(parents=True, exist_ok=True)
    crop = _center_crop_square(image)
    print(f"instruction: {args.instruction}")
    for j, tag in enumerate(out.tags[0]):
        sims = out.similarities[0, j]
        status = "selected" if out.confident[0, j] else "below threshold: unweighted features"
        head, margin = int(out.head[0, j]), float(out.margin[0, j])
        print(f"tag {j}: {tag!r}  head {head}  margin {margin:.4f} ({status})")
        print("  head similarities: " + " ".join(f"{s:+.3f}" for s in sims))
        stem = safe_filename(f"tag{j}_" + "".join(c if c.isalnum() else "_" for c in tag), max_bytes=100)
        similarity = heatmap_overlay(crop, out.dense_similarity[0, j])
        Image.fromarray(similarity).save(out_dir / f"{stem}_similarity.png")
        Image.fromarray(heatmap_overlay(crop, out.weights[0, j])).save(out_dir / f"{stem}_head.png")
    merged = np.linalg.norm(np.asarray(out.features[0], np.float32), axis=-1)
    Image.fromarray(heatmap_overlay(crop, merged)).save(out_dir / "features_norm.png")
    print(f"features {tuple(out.features.shape)}; overlays in {out_dir}")
    return 0


def _center_crop_square(image):
    """The part of the image the encoder sees (shortest-edge resize + center crop), at full resolution."""
    height, width = image.shape[:2]
    side = min(height, width)
    top, left = (height - side) // 2, (width - side) // 2
    return image[top : top + side, left : left + side]


def _segment(args: argparse.Namespace) -> int:
    import math
    from pathlib import Path

    import numpy as np
    from PIL import Image

    from sedino_jax.encoder.segmentation import (
        Segmenter,
        check_background_name,
        label_image,
        load_image,
        overlay,
    )
    from sedino_jax.errors import SedinoError
    from sedino_jax.io import check_writable, safe_filename
    from sedino_jax.towers.prompts import load_class_names, parse_class_names

    patch = _patch_size(args)
    _check_common(args, patch)
    if args.stride is not None and args.stride <= 0:
        raise SedinoError(f"--stride {args.stride}: expected a positive number of pixels")
    if not math.isfinite(args.background):
        raise SedinoError(f"--background {args.background}: expected a finite threshold (negative: none)")
    out_dir = check_writable(args.out, "--out", directory=True)
    try:
        classes = load_class_names(args.classes_file) if args.classes_file else args.classes
    except OSError as error:
        reason = error.strerror or error
        raise SedinoError(f"cannot read --classes-file {args.classes_file}: {reason}") from None
    classes = parse_class_names(classes)  # a bad class list fails before the towers load
    background = None if args.background < 0 else args.background
    check_background_name(classes, background)
    image = load_image(args.image, min_side=patch, max_pixels=args.max_pixels or None)
    encoder = _load_encoder(args)
    segmenter = Segmenter(encoder, size=args.size, slide=args.slide, stride=args.stride,
                          activation=args.activation, background=background,
                          bg_clean=args.bg_clean, pamr=args.pamr, templates=args.templates)
    result = segmenter(image, classes)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = safe_filename(Path(args.image).stem, max_bytes=100)
    label_image(result.labels).save(out_dir / f"{stem}_labels.png")
    Image.fromarray(overlay(image, result.labels)).save(out_dir / f"{stem}_overlay.png")
    counts = np.bincount(result.labels.ravel(), minlength=len(result.class_names))  # by label, not name
    total = result.labels.size
    print("label  class  pixels")
    for i, name in enumerate(result.class_names):
        print(f"{i:5d}  {name}  {int(counts[i])} ({100 * counts[i] / total:.1f}%)")
    print(f"wrote {out_dir / (stem + '_labels.png')} and {out_dir / (stem + '_overlay.png')}")
    return 0
