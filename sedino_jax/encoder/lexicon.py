"""The English lexicon of the instruction parser (`encoder.tags`): the closed word classes (determiners,
pronouns, prepositions, conjunctions, auxiliaries, adverbs, ...), the relational and generic words a tag
never consists of, and the manipulation verbs with their inflections (`verb_lemma`). Nouns and adjectives
are open classes: a word in none of these lists is content.
"""

from __future__ import annotations

import re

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


def is_inflected(word: str) -> bool:
    """An inflection of a lexicon verb ("picked", "opens"), not its base form."""
    return word not in VERBS and verb_lemma(word) is not None
