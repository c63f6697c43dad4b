"""`sedino tags`, `sedino encode`, `sedino segment`: the SeDINO encoder from the command line."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    tags = subparsers.add_parser("tags", help="extract the object tags of robot instructions")
    tags.add_argument("instructions", nargs="+", metavar="INSTR", help="one or more instructions")
    tags.add_argument("--json", action="store_true", help="print one JSON list per instruction, one per line")
    tags.add_argument("--backend", choices=("lexicon", "spacy"), default="lexicon",
                      help="lexicon: offline and deterministic (default); spacy: needs an English model")
    tags.set_defaults(func=_tags)


def _tags(args: argparse.Namespace) -> int:
    import json

    from sedino_jax.encoder.tags import extract_tags

    for instruction in args.instructions:
        tags = extract_tags(instruction, backend=args.backend)
        print(json.dumps(tags, ensure_ascii=False) if args.json else " | ".join(tags))
    return 0
