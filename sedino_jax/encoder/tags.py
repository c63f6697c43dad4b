"""Instruction -> tags: the object noun phrases a robot instruction talks about.

    "put the black bowl in the bottom drawer of the cabinet and close it"
        -> ["black bowl", "bottom drawer", "cabinet"]

The default extractor is deterministic and offline: a shallow parser over a closed-class lexicon.
Function words (determiners, pronouns, prepositions, conjunctions, auxiliaries, adverbs) are known lists;
verbs come from a lexicon of manipulation verbs plus their inflections, decided by position (a verb starts
a clause: "open the drawer", but "the open drawer" is an adjective); every other word is content (nouns
and adjectives are open classes, so an unknown word is treated as part of a noun phrase). A tag is a maximal
run of content words, which keeps adjectives and compound nouns ("cream cheese box"). Then:
  - coordinations split ("both the X and the Y" -> X, Y) but coordinated adjectives stay together
    ("the yellow and white mug");
  - possessives split the possessor off ("the cabinet’s middle drawer" -> cabinet, middle drawer);
  - phrases made only of relational or generic words are dropped ("on top of", "to the left of",
    "at the front", "a piece of", "the same time"), and so is a trailing direction ("the block right");
  - duplicates are dropped, order kept; an instruction without any noun is its own single tag.

The lexicon is English. Words keep every Unicode letter ("the Schüssel" -> ["schüssel"], "pick up the 碗"
-> ["碗"]), and an instruction with no English function word or verb at all is not parsed: it is kept
whole as its one tag, never split into fragments.

`backend="spacy"` uses spaCy's noun chunks instead, where spaCy and an English model are installed.
"""

from __future__ import annotations

import re
import unicodedata

from sedino_jax.encoder.lexicon import (
    ADJECTIVES,
    ADVERBS,
    AUXILIARIES,
    CONJUNCTIONS,
    DETERMINERS,
    MODAL_NOUNS,
    NOUN_FORMS,
    NUMBER_WORDS,
    ORDINAL_OR_ADVERB,
    PARTICLES,
    POSTNOMINAL,
    PREPOSITIONS,
    PRONOUNS,
    RELATIONAL,
    SUBJECT_PRONOUNS,
    TRAILING_DIRECTIONS,
    VERBS,
    is_inflected,
    verb_lemma,
)
from sedino_jax.errors import SedinoError

# --- tokens ----------------------------------------------------------------------------------------------

_APOSTROPHES = dict.fromkeys(map(ord, "’‘ʼ′`´"), "'")
# words are runs of Unicode letters and digits ([^\W_]), so "Schüssel" or "碗" stay whole
_TOKEN = re.compile(r"[^\W_]+(?:[-'][^\W_]+)*'?|[,;:.!?()\[\]\"]")
_CONTRACTIONS = {"it's": ["it", "is"], "that's": ["that", "is"], "let's": ["let", "us"],
                 "what's": ["what", "is"], "there's": ["there", "is"], "here's": ["here", "is"],
                 "where's": ["where", "is"], "i'm": ["i", "am"], "you're": ["you", "are"]}

CONTENT, DET, PRON, PREP, CONJ, AUX, ADV, VERB, NUM, PUNCT, POSS = (
    "content", "det", "pron", "prep", "conj", "aux", "adv", "verb", "num", "punct", "poss")


def _normalize(text: str) -> str:
    text = unicodedata.normalize("NFKC", text).translate(_APOSTROPHES).lower()
    return text.replace("n't", " not").replace("cannot", "can not")


def _tokens(text: str) -> list[str]:
    words: list[str] = []
    for token in _TOKEN.findall(_normalize(text)):
        if token in _CONTRACTIONS:
            words += _CONTRACTIONS[token]
        elif token.endswith("'s") and len(token) > 2:  # possessive (contractions handled above)
            words += [token[:-2], "'s"]
        elif token.endswith("'") and len(token) > 1:  # plural possessive: "the boxes' lids"
            words += [token[:-1], "'s"]
        else:
            words.append(token.replace("'", ""))
    return words


def _lexical_class(word: str) -> str | None:
    """The class a word has whatever its context; None for words decided by context."""
    if word == "'s":
        return POSS
    if not word[0].isalnum():
        return PUNCT
    if word.isdigit() or word in NUMBER_WORDS:
        return NUM
    if word in ORDINAL_OR_ADVERB or word in MODAL_NOUNS:
        return None
    for cls, words in ((CONJ, CONJUNCTIONS), (DET, DETERMINERS), (PRON, PRONOUNS), (AUX, AUXILIARIES),
                       (PREP, PREPOSITIONS), (ADV, ADVERBS)):
        if word in words:
            return cls
    if len(word) > 4 and word.endswith(("ully", "ously", "ively", "ently", "antly", "ately", "ickly",
                                        "ghtly", "ectly", "etely", "owly")):
        return ADV
    return None


def _is_object_start(cls: str | None, word: str | None) -> bool:
    """What may follow an imperative verb: a determiner, a pronoun, a number or a particle."""
    return cls in (DET, PRON, NUM) or word in PARTICLES


def tag_words(instruction: str) -> list[tuple[str, str]]:
    """(word, class) for every token; exposed for tests and debugging."""
    words = _tokens(instruction)
    fixed = [_lexical_class(w) for w in words]
    classes: list[str] = []
    clause_start = True  # where an imperative verb may stand
    for i, word in enumerate(words):
        prev = classes[-1] if classes else None
        nxt_word = words[i + 1] if i + 1 < len(words) else None
        nxt = fixed[i + 1] if i + 1 < len(words) else PUNCT
        cls = fixed[i]
        if cls is None:
            cls = _context_class(word, prev, nxt, nxt_word, clause_start, first=(i == 0))
        if cls == CONJ and word == "as" and nxt_word == "well":  # "as well"
            cls = ADV
        classes.append(cls)
        # a new clause (and so perhaps a verb) starts after a conjunction, punctuation, an auxiliary or
        # subject pronoun ("can you pick ..."), "to" before a verb, and stays open across adverbs
        if cls in (CONJ, PUNCT, AUX) or (cls == PRON and word in SUBJECT_PRONOUNS):
            clause_start = True
        elif word == "to" and nxt_word is not None and verb_lemma(nxt_word) is not None:
            clause_start = True
        elif cls == ADV and clause_start:
            pass
        elif cls == VERB:
            clause_start = "after-verb"
        else:
            clause_start = False
    return list(zip(words, classes, strict=True))


def _context_class(word: str, prev: str | None, nxt: str | None, nxt_word: str | None,
                   clause_start: bool | str, first: bool) -> str:
    inside_phrase = prev in (DET, CONTENT, NUM, POSS)
    if word in ORDINAL_OR_ADVERB:
        return CONTENT if (prev in (DET, POSS, CONTENT) and nxt is None) else ADV
    if word in MODAL_NOUNS:  # "can you ..." vs "the coke can"
        return CONTENT if inside_phrase else AUX
    if word in ("close", "near") and nxt_word == "to":  # "close to the plate"
        return PREP
    if word in POSTNOMINAL and prev == CONTENT:
        return ADV
    lemma = verb_lemma(word)
    if clause_start is True:
        if nxt_word == "of":
            return CONTENT  # "stack of plates ..."
        if nxt_word is None or nxt in (CONJ, PUNCT):
            return VERB if (first and lemma is not None) else CONTENT  # "open" / "... and cover"
        if lemma is not None:
            return VERB
        if _is_object_start(nxt, nxt_word) or word.endswith(("ize", "ise", "ify")):
            return VERB  # an unknown imperative: "nudge the cup", "water the plant"
        return CONTENT
    if clause_start == "after-verb" and lemma is not None and _is_object_start(nxt, nxt_word):
        return VERB  # serial verbs: "go pick up the cup"
    if lemma is not None and prev == CONTENT:
        # after a noun: a reduced relative or participle ("the cup placed on ...", "the bowl sitting ...")
        # or a finite verb of a subject ("the robot picks up ..."); a bare base form is a compound noun
        if word.endswith(("ed", "ing")) and word not in VERBS:
            return VERB
        if is_inflected(word) and _is_object_start(nxt, nxt_word):
            return VERB
    if (prev == CONTENT and word.endswith("ing") and len(word) > 5 and word not in NOUN_FORMS
            and nxt == PREP):
        return VERB  # an unlisted participle before a preposition: "the block resting on the plate"
    return CONTENT


def _phrases(tagged: list[tuple[str, str]]) -> list[list[str]]:
    """Maximal runs of content words; coordinated adjectives joined ("yellow and white mug")."""
    phrases: list[list[str]] = []
    current: list[str] = []
    joined_by_and = False
    for i, (word, cls) in enumerate(tagged):
        if cls == CONTENT:
            if not current and joined_by_and and phrases:
                # "yellow and white mug": the previous phrase was all adjectives and this one follows
                # the conjunction directly (no determiner): one phrase
                current = phrases.pop() + [tagged[i - 1][0]]
            current.append(word)
            joined_by_and = False
            continue
        if current:
            phrases.append(current)
        joined_by_and = (
            cls == CONJ and word in ("and", "or") and bool(current)
            and all(w in ADJECTIVES for w in current)
            and i + 1 < len(tagged) and tagged[i + 1][1] == CONTENT
        )
        current = []
    if current:
        phrases.append(current)
    return phrases


def _lexicon_tags(instruction: str) -> list[str]:
    tags = []
    for phrase in _phrases(tag_words(instruction)):
        while len(phrase) > 1 and phrase[-1] in TRAILING_DIRECTIONS:
            phrase = phrase[:-1]
        if not all(w in RELATIONAL for w in phrase):
            tags.append(" ".join(phrase))
    return tags


def _spacy_tags(instruction: str) -> list[str]:
    nlp = _spacy_model()
    tags = []
    for chunk in nlp(unicodedata.normalize("NFKC", instruction).translate(_APOSTROPHES)).noun_chunks:
        words = [t.text.lower() for t in chunk if t.pos_ in ("NOUN", "PROPN", "ADJ", "NUM", "X")
                 and t.dep_ != "poss" and t.text.lower() not in DETERMINERS]
        for t in chunk:  # possessor as its own tag
            if t.dep_ == "poss" and t.pos_ in ("NOUN", "PROPN"):
                tags.append(t.text.lower())
        if words and not all(w in RELATIONAL for w in words):
            tags.append(" ".join(words))
    return tags


_SPACY = {}


def _spacy_model():
    if "nlp" not in _SPACY:
        try:
            import spacy
        except ImportError:
            raise SedinoError("the spaCy tag backend needs spaCy (pip install spacy)") from None
        for name in ("en_core_web_sm", "en_core_web_md", "en_core_web_lg", "en_core_web_trf"):
            try:
                _SPACY["nlp"] = spacy.load(name)
                break
            except OSError:
                continue
        else:
            raise SedinoError("the spaCy tag backend needs an English model "
                              "(python -m spacy download en_core_web_sm)")
    return _SPACY["nlp"]


def spacy_available() -> bool:
    try:
        _spacy_model()
    except SedinoError:
        return False
    return True


def _looks_english(instruction: str) -> bool:
    """Whether the English lexicon can parse it: some token is an English closed-class word or verb."""
    closed = (DETERMINERS, PRONOUNS, PREPOSITIONS, CONJUNCTIONS, AUXILIARIES, ADVERBS)
    return any(any(w in words for words in closed) or verb_lemma(w) is not None
               for w in _tokens(instruction))


def extract_tags(instruction: str, backend: str = "lexicon") -> list[str]:
    """The tags of one instruction, in order of appearance, without duplicates; never empty."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise SedinoError(f"empty instruction {instruction!r}: expected text such as 'open the top drawer'")
    if backend == "lexicon":
        tags = _lexicon_tags(instruction) if _looks_english(instruction) else []
    elif backend == "spacy":
        tags = _spacy_tags(instruction)
    else:
        raise SedinoError(f"unknown tag backend {backend!r}; expected 'lexicon' or 'spacy'")
    tags = list(dict.fromkeys(tags))
    return tags or [" ".join(instruction.split())]


