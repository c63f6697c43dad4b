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
        sub.add_argument("out", metavar="OUT", help="output checkpoint directory")
        sub.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
        sub.add_argument("--verify", action="store_true", help="compare with the PyTorch model on a photo")
        module = importlib.import_module(module_name)
        if hasattr(module, "add_arguments"):
            module.add_arguments(sub)
        sub.set_defaults(func=module.convert_cli)
