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

from sedino_jax.errors import SedinoError

# --- closed classes --------------------------------------------------------------------------------------

DETERMINERS = frozenset(
    "the a an this that these those some any each every both either neither all another other others its "
    "their his her my your our whose which what no few several many much more most such same certain "
    "whichever whatever".split()
)
PRONOUNS = frozenset(
    "it them they itself themselves he she him me i we us you yourself myself something anything "
    "everything nothing someone anyone everyone somebody anybody here there where who whom".split()
)
SUBJECT_PRONOUNS = frozenset("i you we they he she".split())
PREPOSITIONS = frozenset(
    "in on onto into inside under underneath below beneath above over behind to from at by near nearby "
    "between beside besides with within without of off out through throughout toward towards across along "
    "alongside around against upon among amongst beyond past via atop for like than about up down next "
    "away apart aside per except including opposite outside inward outward".split()
)
# particles that follow a verb ("pick up", "put down", "knock over"); also prepositions, so boundaries
PARTICLES = frozenset("up down away out back off aside apart over around".split())
CONJUNCTIONS = frozenset(
    "and or but then while nor so yet plus once when until till whereas if because unless although though "
    "as after before whether".split()
)
AUXILIARIES = frozenset(
    "is are was were be been being am do does did done could should would will shall may might must have "
    "has had let lets please kindly gonna wanna gotta not never dont don't doesnt doesn't didnt didn't "
    "cant can't cannot wont won't shouldnt shouldn't try trying tried attempt make sure ensure want wants "
    "need needs like would've".split()
)
ADVERBS = frozenset(
    "carefully gently slowly quickly fast again just only also together upright completely fully halfway "
    "very really now first finally lastly afterwards afterward immediately firmly tightly softly lightly "
    "straight directly simply still even already securely properly neatly safely closer further farther "
    "forward forwards backward backwards sideways upward upwards downward downwards clockwise "
    "counterclockwise anticlockwise counter-clockwise anti-clockwise horizontally vertically slightly "
    "partially partly entirely totally thoroughly briefly steadily smoothly precisely exactly roughly "
    "somewhat quite too enough then thereafter meanwhile subsequently ok okay yes twice thrice".split()
)
NUMBER_WORDS = frozenset(
    "two three four five six seven eight nine ten eleven twelve dozen twenty hundred".split()
)
# determiner-like words only before content ("the first drawer"); elsewhere they are adverbs ("first, ...")
ORDINAL_OR_ADVERB = frozenset("first next last second third back".split())
# words that also are verbs/modals but are nouns after a determiner or another noun ("the coke can")
MODAL_NOUNS = frozenset({"can"})

ADJECTIVES = frozenset(
    # colours and shades
    "black white red green blue yellow orange purple pink brown gray grey silver gold golden beige cyan "
    "magenta violet tan navy maroon turquoise teal olive lime dark light bright pale colorful colourful "
    # size and shape
    "big small large little tiny huge tall short long wide narrow thick thin medium mini round square "
    "rectangular circular triangular cylindrical flat oval "
    # material and state
    "wooden wood metal metallic plastic glass ceramic porcelain paper cardboard rubber steel stainless "
    "leather cloth fabric open opened closed empty full clean dirty hot cold warm wet dry new old broken "
    "soft hard heavy striped spotted plaid checkered patterned shiny transparent clear stuffed "
    # position and order
    "left right top bottom middle front back rear upper lower inner outer near far nearest farthest "
    "furthest closest leftmost rightmost topmost bottommost central center centre first second third "
    "last other remaining single".split()
)
# a phrase made only of these names a place or an amount, not an object: dropped
RELATIONAL = frozenset(
    "left right top bottom middle front back rear side sides center centre edge edges corner corners end "
    "ends inside outside interior exterior surface underside area part half position spot location place "
    "direction way time times moment one ones upper lower near far nearest closest farthest furthest "
    "leftmost rightmost topmost bottommost central first second third last other rest same bit piece "
    "pieces pair handful bunch couple lot lots kind type sort number amount group thing things stuff "
    "another remaining single while little degree degrees inch inches cm centimeter centimeters "
    "centimetre centimetres mm millimeter millimeters meter meters metre metres second seconds".split()
)
# superlatives that follow a noun ("the cup closest to the plate"): a boundary, not part of the name
POSTNOMINAL = frozenset("closest nearest farthest furthest closer nearer".split())
# directions and states that trail a phrase ("rotate the block right", "leave the door open")
TRAILING_DIRECTIONS = frozenset("left right open shut closed".split())

# --- verbs -----------------------------------------------------------------------------------------------

VERBS = frozenset(
    "pick put place open close turn push pull move lift grab grasp take stack unstack slide rotate flip wipe "
    "pour drop insert remove hang fold unfold press knock set lay bring hand give throw toss shut switch "
    "fill empty clean cut stir sweep transfer carry hold release reach go navigate point touch tap unplug "
    "plug screw unscrew cover uncover wrap unwrap scoop arrange sort gather collect fetch retrieve get find "
    "locate use make let keep leave return deliver position align center centre flatten straighten squeeze "
    "shake twist spin roll tilt lean hit kick mop wash dry load unload pack unpack feed serve store drag "
    "erase paint relocate shift rearrange swap exchange replace lower raise drape spread cook fry boil "
    "heat microwave bake chop slice peel grate mix blend whisk knead dip dunk rinse scrub dust vacuum "
    "tidy organize organise clear stow hide show look watch bring fetch pass pinch poke nudge tip tilt "
    "topple upend invert reorient orient face aim steer guide lead follow approach come walk drive "
    "spray squirt sprinkle pinch hook unhook latch unlatch lock unlock zip unzip button unbutton tie untie "
    "attach detach connect disconnect mount dismount install uninstall assemble disassemble build "
    "separate combine join split divide break crush smash tear rip crumple flatten stretch bend "
    "fasten unfasten tighten loosen seal unseal cap uncap lid unlid staple tape glue stick unstick "
    "play write draw color colour mark label sign type dial call ring beat tuck untuck fluff smooth "
    "iron button roll unroll stand sit lie wait stop start begin continue finish repeat try "
    "help need want like grip regrasp regrip wiggle jiggle rock shove yank tug jerk fling flick "
    "toggle flip rotate revolve wind unwind crank pump press depress".split()
)
IRREGULAR_VERBS = {
    "took": "take", "taken": "take", "brought": "bring", "held": "hold", "threw": "throw", "thrown": "throw",
    "hung": "hang", "laid": "lay", "got": "get", "gotten": "get", "gave": "give", "given": "give",
    "made": "make", "spun": "spin", "swept": "sweep", "stuck": "stick", "went": "go", "gone": "go",
    "found": "find", "kept": "keep", "came": "come", "led": "lead", "shook": "shake", "broke": "break",
    "broken": "break", "tore": "tear", "torn": "tear", "drew": "draw", "drawn": "draw", "wrote": "write",
    "written": "write", "stood": "stand", "sat": "sit", "lay": "lie", "drove": "drive", "wound": "wind",
    "lying": "lie", "tying": "tie", "untying": "untie", "dying": "dye",
}
# -ing/-ed words that are nouns in robot scenes; never read as verbs
NOUN_FORMS = frozenset(
    "ceiling building painting clothing dressing filling stuffing seasoning topping icing frosting "
    "wrapping packaging opening railing bedding ring string thing spring sling king wing pudding "
    "towel lid sled bed shed seed weed reed bread thread earring earrings tubing piping lining wiring "
    "sibling dumpling dumplings sapling duckling seedling morning evening awning shortening".split()
)
_DOUBLE_CONSONANT = re.compile(r"([bcdfgklmnprstvz])\1$")


def verb_lemma(word: str) -> str | None:
    """The base verb of an (inflected) word if it is in the verb lexicon, else None."""
    if word in NOUN_FORMS:
        return None
    if word in VERBS:
        return word
    if word in IRREGULAR_VERBS:
        return IRREGULAR_VERBS[word]
    candidates = []
    for suffix in ("ing", "ed", "es", "s"):
        if word.endswith(suffix) and len(word) > len(suffix) + 1:
            stem = word[: -len(suffix)]
            candidates += [stem, stem + "e"]
            if _DOUBLE_CONSONANT.search(stem):
                candidates.append(stem[:-1])
            if suffix in ("ed", "es") and stem.endswith("i"):
                candidates.append(stem[:-1] + "y")
    for candidate in candidates:
        if candidate in VERBS:
            return candidate
    return None


def _is_inflected(word: str) -> bool:
    return word not in VERBS and verb_lemma(word) is not None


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
        if _is_inflected(word) and _is_object_start(nxt, nxt_word):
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


