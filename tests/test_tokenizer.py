"""The CLIP tokenizer against Hugging Face `CLIPTokenizer` (Rust BPE), built here from the shipped vocab."""

from __future__ import annotations

import gzip
import hashlib
import json

import numpy as np
import pytest

from sedino_jax.errors import SedinoError
from sedino_jax.towers.tokenizer import BOS_ID, EOS_ID, VOCAB_PATH, ClipTokenizer, tokenize

VOCAB_SHA256 = "924691ac288e54409236115652ad4aa250f48203de50a9e4722a6ecd48d6804a"

CORPUS = [
    "a photo of a cat",
    "",
    "   ",
    "A Photo Of A CAT",
    "Hello, World!!! It's 2026... don't #tags @user e-mail: x@y.org",
    "pick up the red block; then place it in the bowl?!",
    "''s 's'S 'LL they'VE i'm",
    "café naïve Ä ß ﬁ e\u0301 Å",  # combining accent -> NFC
    "ΣΑΣ ΟΔΟΣ İstanbul ǅ",  # final sigma and special lower-casing
    "emoji 🤖🐱\u200d👤 👍🏽 🇫🇷 ❤️",
    "中文 日本語のテキスト 한국어 עברית العربية हिन्दी",
    "1234567890 3.14 1,000,000 ½ ²",
    "tab\tnew\nline\r\n  spaced\u00a0nbsp\u3000ideographic\u2028sep",
    "\x1c\x1d\x1e\x1f\x85\x0b\x0c control-ish whitespace \u200b\ufeff",
    "\x00\x01\x7f odd bytes",
    "<|startoftext|>hi<|endoftext|> and <|ENDOFTEXT|> <|endoftext",
    "&amp; &lt;b&gt; html",
    "x" * 300,
    " ".join(["word"] * 100),  # 100 tokens: truncated
    "antidisestablishmentarianism supercalifragilisticexpialidocious",
]


def _bytes_to_unicode() -> dict[int, str]:
    # GPT-2's byte -> printable-character table, written out independently of the package.
    keep = [b for b in range(256) if 33 <= b <= 126 or 161 <= b <= 172 or 174 <= b <= 255]
    table = {b: chr(b) for b in keep}
    extra = 0
    for b in range(256):
        if b not in table:
            table[b] = chr(256 + extra)
            extra += 1
    return table


@pytest.fixture(scope="module")
def hf_tokenizer(tmp_path_factory):
    from transformers import CLIPTokenizer

    raw = VOCAB_PATH.read_bytes()
    assert hashlib.sha256(raw).hexdigest() == VOCAB_SHA256
    lines = gzip.decompress(raw).decode("utf-8").split("\n")
    merges = lines[1 : 1 + 48894]
    # OpenAI's order: the printable bytes, the remapped ones, the same with </w>, the merges, the specials.
    table = _bytes_to_unicode()
    ordered = [table[b] for b in range(256) if table[b] == chr(b)] + [
        table[b] for b in range(256) if table[b] != chr(b)
    ]
    vocab = ordered + [s + "</w>" for s in ordered] + ["".join(m.split()) for m in merges]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    directory = tmp_path_factory.mktemp("clip_tokenizer")
    (directory / "vocab.json").write_text(json.dumps({t: i for i, t in enumerate(vocab)}))
    (directory / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    return CLIPTokenizer.from_pretrained(str(directory))


def test_known_ids():
    ids = tokenize(["a photo of a cat"])
    assert ids.dtype == np.int32 and ids.shape == (1, 77)
    assert ids[0, :7].tolist() == [49406, 320, 1125, 539, 320, 2368, 49407]
    assert (ids[0, 7:] == EOS_ID).all()


def test_vocab_size():
    assert ClipTokenizer().vocab_size == 49408


def test_ids_equal_hugging_face(hf_tokenizer):
    ours = tokenize(CORPUS)
    ref = np.array(hf_tokenizer(CORPUS, padding="max_length", max_length=77, truncation=True)["input_ids"])
    for text, a, b in zip(CORPUS, ours, ref, strict=True):
        assert a.tolist() == b.tolist(), text


def test_untruncated_encoding_equals_hugging_face(hf_tokenizer):
    tokenizer = ClipTokenizer()
    for text in CORPUS:
        assert tokenizer.encode(text) == hf_tokenizer(text, add_special_tokens=False)["input_ids"], text


def test_truncation_keeps_eot_and_openai_padding():
    ids = tokenize(["word " * 200, "hi"], pad_id=0)
    assert ids[0, 0] == BOS_ID and ids[0, 76] == EOS_ID and (ids[0, 1:76] != EOS_ID).all()
    assert ids[1, :3].tolist() == [BOS_ID, 1883, EOS_ID] and (ids[1, 3:] == 0).all()


def test_empty_string_and_single_text():
    assert tokenize("")[0, :2].tolist() == [BOS_ID, EOS_ID]
    assert tokenize([]).shape == (0, 77)


@pytest.mark.parametrize("bad", [[None], ["ok", 3], [b"bytes"]])
def test_non_string_is_a_clear_error(bad):
    with pytest.raises(SedinoError, match="list of strings"):
        tokenize(bad)
