"""`sedino convert {dinov2,clip,aligner} SRC OUT [--verify] [--overwrite] [--install]`: PyTorch weights to a
checkpoint (the conversions are weights_conversion/)."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable

log = logging.getLogger(__name__)

# family -> help text, in the order `sedino convert --help` lists them
FAMILIES: dict[str, str] = {
    "dinov2": "DINOv2 (HF directory, facebookresearch .pth, Hub id) -> DINOv2",
    "clip": "CLIP (Hugging Face dir, OpenAI .pt, open_clip state dict) -> CLIP",
    "aligner": "Talk2DINO projection (CLIP text -> DINOv2) -> aligner φ",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("convert", help="convert PyTorch weights to an Orbax checkpoint")
    families = parser.add_subparsers(dest="family", metavar="FAMILY", required=True)
    extra_arguments = {"dinov2": _dinov2_arguments, "clip": _clip_arguments, "aligner": _aligner_arguments}
    run = {"dinov2": _convert_dinov2, "clip": _convert_clip, "aligner": _convert_aligner}
    for name, help_text in FAMILIES.items():
        sub = families.add_parser(name, help=help_text)
        sub.add_argument("src", metavar="SRC", help="checkpoint file, Hugging Face directory, or Hub id")
        sub.add_argument("out", metavar="OUT", nargs="?", help="output checkpoint dir (or --install)")
        sub.add_argument("--install", action="store_true",
                         help="write to $SEDINO_HOME (default ~/.cache/sedino), where the CLIs and the "
                              "demo look for it by default")
        sub.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
        sub.add_argument("--verify", action="store_true", help="compare with the PyTorch model on a photo")
        extra_arguments[name](sub)
        sub.set_defaults(func=_with_install(name, run[name]))


def _with_install(family: str, convert: Callable[[argparse.Namespace], int]):
    """`--install`: OUT becomes sedino_jax.home.checkpoint_path(family)."""

    def run(args: argparse.Namespace) -> int:
        import os

        from sedino_jax.errors import SedinoError
        from sedino_jax.home import checkpoint_path

        if args.install:
            target = str(checkpoint_path(family))
            if args.out and os.path.abspath(args.out) != os.path.abspath(target):
                raise SedinoError(f"give OUT or --install (which writes {target}), not both")
            args.out = target
        elif not args.out:
            raise SedinoError(f"OUT is required (or --install to write {checkpoint_path(family)})")
        return convert(args)

    return run


# ------------------------------------------------------------------------------------------- dinov2
def _dinov2_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--num-heads",
        type=int,
        default=None,
        help="heads, for facebookresearch checkpoints of non-standard width (default: width / 64)",
    )
    parser.add_argument("--image", default=None, help="photo for --verify (default: a scikit-image photo)")


def _convert_dinov2(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sedino_jax.checkpoint import check_checkpoint_target, save_checkpoint
    from sedino_jax.errors import ConversionError, SedinoError
    from weights_conversion import dinov2

    out = Path(args.out)
    check_checkpoint_target(out, overwrite=args.overwrite)  # refuse before the (slow) conversion
    if args.num_heads is not None and args.num_heads <= 0:
        raise ConversionError(f"--num-heads {args.num_heads}: expected a positive number of heads")
    params, config = dinov2.convert(args.src, num_heads=args.num_heads)
    log.info(f"converted {args.src}: DINOv2 {dinov2.describe(config)}, origin {config.origin}")
    if args.verify:
        image = None
        if args.image:
            import numpy as np
            from PIL import Image

            try:
                image = np.asarray(Image.open(args.image).convert("RGB"))
            except OSError as error:
                raise SedinoError(f"cannot read --image {args.image}: {error}") from None
        results = dinov2.verify(args.src, params, config, image=image)
        reference = "facebookresearch reference" if config.origin.startswith("facebookresearch") else \
            "transformers"
        print(f"verify: PyTorch {reference} vs Flax, float32, highest matmul precision")
        print(f"  {'size':>9}  {'output':<16} {'max abs err':>12} {'max rel err':>12}")
        for size, per_output in results.items():
            for name, (abs_err, rel_err) in per_output.items():
                print(f"  {size:>9}  {name:<16} {abs_err:12.3e} {rel_err:12.3e}")
        worst = max(rel for per_size in results.values() for _, rel in per_size.values())
        if worst > dinov2.VERIFY_TOLERANCE:
            raise SedinoError(
                f"verification failed: max relative error {worst:.2e} > {dinov2.VERIFY_TOLERANCE:g}; "
                "nothing was written"
            )
    save_checkpoint(out, params, {**config.to_dict(), "source": str(args.src)}, overwrite=args.overwrite)
    log.info(f"wrote {out}")
    return 0


# --------------------------------------------------------------------------------------------- clip
def _clip_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--hidden-act", choices=("quick_gelu", "gelu"), default=None,
                        help="MLP activation of an OpenAI/open_clip file (default quick_gelu, as OpenAI's "
                             "models; open_clip models without '-quickgelu' in their name use gelu)")


def _convert_clip(args: argparse.Namespace) -> int:
    from sedino_jax.checkpoint import check_checkpoint_target, save_checkpoint
    from sedino_jax.errors import ConversionError
    from weights_conversion import clip

    check_checkpoint_target(args.out, overwrite=args.overwrite)  # refuse before the (slow) conversion
    state, config, kind = clip.load_source(args.src, hidden_act=args.hidden_act)
    what = "a Hugging Face CLIPModel" if kind == "hf" else "an OpenAI-layout CLIP"
    params = clip.hf_to_params(state, config, what=what)
    if args.verify:
        errors = clip.verify(params, config, state)
        for name, (abs_err, rel_err) in errors.items():
            print(f"verify {name:5s} features vs PyTorch: max abs error {abs_err:.2e}, "
                  f"max relative {rel_err:.2e}")
        worst = max(rel for _, rel in errors.values())
        if worst > 1e-4:
            raise ConversionError(f"converted CLIP differs from PyTorch (relative error {worst:.2e})")
    save_checkpoint(args.out, params, {**config.to_dict(), "source": str(args.src)}, overwrite=args.overwrite)
    log.info(f"wrote CLIP ({clip.describe(config)}) to {args.out}")
    return 0


# ------------------------------------------------------------------------------------------ aligner
def _aligner_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--act", choices=("tanh", "gelu", "relu"), default="tanh",
                        help="hidden activation of the weights (Talk2DINO: tanh; SeDINO: gelu)")


def _convert_aligner(args: argparse.Namespace) -> int:
    from sedino_jax.checkpoint import check_checkpoint_target, save_checkpoint
    from sedino_jax.errors import ConversionError
    from weights_conversion import aligner
    from weights_conversion.state_dict import read_state_dict

    check_checkpoint_target(args.out, overwrite=args.overwrite)  # refuse before reading anything
    state = read_state_dict(args.src)
    params, config = aligner.convert_state_dict(state, act=args.act)
    if args.verify:
        err = aligner.verify(state, params, config)
        print(f"verify: max relative difference to the PyTorch projection {err:.2e}")
        if err > 1e-4:
            raise ConversionError(f"converted aligner differs from PyTorch (relative error {err:.2e})")
    save_checkpoint(args.out, params, {**config.to_dict(), "source": str(args.src)}, overwrite=args.overwrite)
    log.info(f"wrote aligner {config.text_dim}->{config.vision_dim} ({config.act}, "
             f"{config.hidden_layers} hidden layer(s)) to {args.out}")
    return 0
