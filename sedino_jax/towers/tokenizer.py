"""CLIP's byte-level BPE tokenizer, giving the same ids as Hugging Face `CLIPTokenizer` (transformers 5.x).

The vocabulary is OpenAI's `bpe_simple_vocab_16e6.txt.gz` (MIT, shipped in `sedino_jax/assets/`): 256 byte
symbols, the same 256 with the end-of-word marker `</w>`, 48,894 merges, then `<|startoftext|>` (49406) and
`<|endoftext|>` (49407): 49,408 tokens.

Text cleaning follows Hugging Face's tokenizer, not OpenAI's: Unicode NFC, every whitespace run collapsed to
one space, lower-casing; no `ftfy` repair and no HTML unescaping (OpenAI's `SimpleTokenizer` does both, so
"&amp;" or mojibake tokenise differently there). The literal strings `<|startoftext|>` / `<|endoftext|>` in
a text become the special ids, as in both references.

Every text becomes exactly `context_length` (77) ids: `[49406, tokens..., 49407, pad...]`. Texts longer
than that are truncated to their first 75 tokens and still end with 49407 (never an error). Padding uses
49407 by default, which is what `CLIPTokenizer(..., padding="max_length")` produces; OpenAI's and
open_clip's tokenizers pad with 0 instead (`pad_id=0`). The text tower pools at the first end-of-text
token under a causal mask, so the padding id never changes any feature.
"""

from __future__ import annotations

import functools
import gzip
import unicodedata
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import regex

from sedino_jax.errors import SedinoError

BOS_ID = 49406  # <|startoftext|>
EOS_ID = 49407  # <|endoftext|>
CONTEXT_LENGTH = 77
VOCAB_PATH = Path(__file__).resolve().parent.parent / "assets" / "bpe_simple_vocab_16e6.txt.gz"
_SPECIAL = {"<|startoftext|>": BOS_ID, "<|endoftext|>": EOS_ID}

# Hugging Face's pre-tokenizer: CLIP's word pattern, then the GPT-2 byte-level pattern on each piece (the
# second split only matters for pieces such as "<|endoftext|>" that reached it through lower-casing).
_CLIP_WORDS = regex.compile(
    r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""
)
_GPT2_WORDS = regex.compile(r"""'s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+""")
_SPECIAL_SPLIT = regex.compile(r"(<\|startoftext\|>|<\|endoftext\|>)")
_WHITESPACE_RUN = regex.compile(r"\s+")


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2's reversible map from the 256 byte values to printable characters (used by CLIP's vocab)."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1),
                 *range(ord("®"), ord("ÿ") + 1)]
    chars = list(printable)
    extra = 0
    for byte in range(256):
        if byte not in printable:
            printable.append(byte)
            chars.append(256 + extra)
            extra += 1
    return {byte: chr(c) for byte, c in zip(printable, chars, strict=True)}


class ClipTokenizer:
    """`tokenizer(texts) -> int32 (B, 77)`; see the module docstring for the rules."""

    def __init__(self, context_length: int = CONTEXT_LENGTH, pad_id: int = EOS_ID):
        if context_length < 2:
            raise SedinoError(f"context_length must be at least 2 (BOS and EOS), got {context_length}")
        self.context_length = context_length
        self.pad_id = pad_id
        lines = gzip.decompress(VOCAB_PATH.read_bytes()).decode("utf-8").split("\n")
        merges = [tuple(line.split()) for line in lines[1 : 49152 - 256 - 2 + 1]]
        self.byte_encoder = _bytes_to_unicode()
        symbols = list(self.byte_encoder.values())
        vocab = symbols + [s + "</w>" for s in symbols] + ["".join(m) for m in merges] + list(_SPECIAL)
        self.encoder = {token: i for i, token in enumerate(vocab)}
        self.merge_ranks = {merge: rank for rank, merge in enumerate(merges)}
        self._bpe_cache: dict[str, list[int]] = {}

    @property
    def vocab_size(self) -> int:
        return len(self.encoder)

    def _bpe(self, word: str) -> list[int]:
        """Ids of one pre-token (already byte-mapped), merging the lowest-ranked pair first."""
        if word in self._bpe_cache:
            return self._bpe_cache[word]
        parts = [*word[:-1], word[-1] + "</w>"]
        while len(parts) > 1:
            pairs = {(parts[i], parts[i + 1]) for i in range(len(parts) - 1)}
            best = min(pairs, key=lambda pair: self.merge_ranks.get(pair, float("inf")))
            if best not in self.merge_ranks:
                break
            merged, i = [], 0
            while i < len(parts):
                if i < len(parts) - 1 and (parts[i], parts[i + 1]) == best:
                    merged.append(parts[i] + parts[i + 1])
                    i += 2
                else:
                    merged.append(parts[i])
                    i += 1
            parts = merged
        ids = [self.encoder[p] for p in parts]
        self._bpe_cache[word] = ids
        return ids

    def _normalise(self, text: str) -> str:
        text = unicodedata.normalize("NFC", text)
        text = _WHITESPACE_RUN.sub(" ", text)
        # Char by char, as the Rust normaliser does (no context-dependent final sigma).
        return "".join(c.lower() for c in text)

    def encode(self, text: str) -> list[int]:
        """Token ids of one text, without BOS/EOS, truncation or padding."""
        ids: list[int] = []
        for segment in _SPECIAL_SPLIT.split(text):
            if segment in _SPECIAL:
                ids.append(_SPECIAL[segment])
                continue
            for piece in _CLIP_WORDS.findall(self._normalise(segment)):
                for word in _GPT2_WORDS.findall(piece):
                    ids.extend(self._bpe("".join(self.byte_encoder[b] for b in word.encode("utf-8"))))
        return ids

    def __call__(self, texts: Sequence[str] | str) -> np.ndarray:
        """int32 (B, context_length): BOS, tokens (truncated to context_length - 2), EOS, padding."""
        if isinstance(texts, str):
            texts = [texts]
        if not isinstance(texts, Sequence):
            raise SedinoError(f"tokenize expects a list of strings, got {type(texts).__name__}")
        out = np.full((len(texts), self.context_length), self.pad_id, dtype=np.int32)  # (B, 77)
        for row, text in enumerate(texts):
            if not isinstance(text, str):
                raise SedinoError(
                    f"tokenize expects a list of strings; item {row} is a {type(text).__name__}: {text!r:.80}"
                )
            ids = [BOS_ID, *self.encode(text)[: self.context_length - 2], EOS_ID]
            out[row, : len(ids)] = ids
        return out


@functools.cache
def get_tokenizer(context_length: int = CONTEXT_LENGTH, pad_id: int = EOS_ID) -> ClipTokenizer:
    """A shared tokenizer (loading the vocabulary takes ~0.3 s)."""
    return ClipTokenizer(context_length, pad_id)


def tokenize(
    texts: Sequence[str] | str, context_length: int = CONTEXT_LENGTH, pad_id: int = EOS_ID
) -> np.ndarray:
    """CLIP token ids, int32 (B, context_length), equal to Hugging Face `CLIPTokenizer` with
    `padding="max_length", max_length=77, truncation=True` (pad_id=49407) or to OpenAI's with pad_id=0."""
    return get_tokenizer(context_length, pad_id)(texts)
