"""`sedino convert {dinov2,clip,aligner} SRC OUT [--verify] [--overwrite]`."""

from __future__ import annotations

import argparse

# Each model family adds a parser here: name -> (module with `convert_cli(args)`, help text).
FAMILIES: dict[str, tuple[str, str]] = {
    "dinov2": ("weights_conversion.dinov2", "DINOv2 (HF directory, facebookresearch .pth, Hub id) -> DINOv2"),
    "clip": ("weights_conversion.clip", "CLIP (Hugging Face dir, OpenAI .pt, open_clip state dict) -> CLIP"),
    "aligner": ("weights_conversion.aligner", "Talk2DINO projection (CLIP text -> DINOv2) -> aligner φ"),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    import importlib

    parser = subparsers.add_parser("convert", help="convert PyTorch weights to an Orbax checkpoint")
    families = parser.add_subparsers(dest="family", metavar="FAMILY", required=True)
    for name, (module_name, help_text) in FAMILIES.items():
        sub = families.add_parser(name, help=help_text)
        sub.add_argument("src", metavar="SRC", help="checkpoint file, Hugging Face directory, or Hub id")
        sub.add_argument("out", metavar="OUT", nargs="?", help="output checkpoint dir (or --install)")
        sub.add_argument("--install", action="store_true",
                         help="write to $SEDINO_HOME (default ~/.cache/sedino), where the CLIs and the "
                              "demo look for it by default")
        sub.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
        sub.add_argument("--verify", action="store_true", help="compare with the PyTorch model on a photo")
        module = importlib.import_module(module_name)
        if hasattr(module, "add_arguments"):
            module.add_arguments(sub)
        sub.set_defaults(func=_with_install(name, module.convert_cli))


def _with_install(family: str, convert_cli):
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
        return convert_cli(args)

    return run
