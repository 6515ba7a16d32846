"""Ego4D narrations -> task strings like the robot tasks' instructions.

Ego4D narrates what the camera wearer ("C") does in the third person, tagged by who acts::

    "#C C picks up a knife from the table."       -> "pick up a knife from the table"
    "#C C opens the drawer with his left hand"    -> "open the drawer with the left hand"
    "#O man X hands C a cup"                      -> dropped: other_person
    "#C C moves #unsure"                          -> dropped: unsure
    "#summary C cooks in the kitchen"             -> dropped: summary

Rules of :func:`clean_narration`, in order:

1. Empty or whitespace-only text is dropped (``empty``).
2. Any ``#unsure`` tag, anywhere, drops the narration (``unsure``): the annotator could not tell
   what happens, so the text does not describe the clip.
3. ``#summary`` lines are dropped (``summary``): they describe minutes of video, not one action.
4. ``#O`` (another person acts) is dropped (``other_person``): the clip's hands would not be the
   camera wearer's, so the task string would not match the keypoints.
5. A leading ``#C`` tag and the subject ``C`` are removed. When either was present the text was a
   third-person narration, so the first verb is put in its base form (:func:`lemmatize_verb`,
   skipping adverbs such as "slowly" or "then") and the camera wearer's possessive before a body
   part becomes "the" ("his left hand" -> "the left hand"; "her", "their" alike). The possessive
   is rewritten only before a body part because elsewhere "her"/"his" may mean someone else
   ("C gives her the cup"). Text with neither tag nor subject (a manifest of instructions such as
   "pick up the cup") is taken as an instruction already and only normalised.
6. Normalisation: control characters (NUL, tabs, newlines, ...) become spaces, lowercase,
   trailing punctuation stripped, runs of spaces collapsed. Text empty after this (e.g. "#C C")
   is dropped (``empty``).

Only the first verb is lemmatised: "C picks up a knife and cuts an onion" gives "pick up a knife
and cuts an onion". Finding further verbs would need a part-of-speech tagger (a new dependency),
and guessing them from "and" breaks nouns ("and carrots").
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "DROP_EMPTY",
    "DROP_OTHER_PERSON",
    "DROP_SUMMARY",
    "DROP_UNSURE",
    "CleanedNarration",
    "clean_narration",
    "lemmatize_verb",
]

# Skip reasons (also the keys of ``SkipReport.counts``).
DROP_EMPTY = "empty"
DROP_UNSURE = "unsure"
DROP_SUMMARY = "summary"
DROP_OTHER_PERSON = "other_person"

# Third-person forms the suffix rules in lemmatize_verb get wrong, plus the truly irregular ones.
_IRREGULAR_VERBS = {
    "is": "be",
    "has": "have",
    "does": "do",
    "undoes": "undo",
    "redoes": "redo",
    "goes": "go",
    "dies": "die",
    "lies": "lie",
    "ties": "tie",
    "unties": "untie",
    "tiptoes": "tiptoe",
    "focuses": "focus",
}

# Adverbs between the subject and the verb ("C slowly picks", "C then opens").
_ADVERBS = {"then", "also", "still", "again", "just", "now", "first", "further", "almost"}

_BODY_PART = (
    r"(?:(?:left|right|both|other)\s+)?"
    r"(?:hands?|fingers?|thumbs?|palms?|wrists?|arms?|elbows?|legs?|knees?|feet|foot|"
    r"head|face|mouth|lap|body|shoulders?)"
)
_POSSESSIVE_BODY_PART = re.compile(rf"\b(?:his|her|their)\s+(?={_BODY_PART}\b)")
_LEADING_TAG_C = re.compile(r"^#c\b\s*")
_LEADING_SUBJECT_C = re.compile(r"^c\b\s*")
_TRAILING_PUNCT = re.compile(r"[\s.,;:!?]+$")
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


@dataclass(frozen=True)
class CleanedNarration:
    """The task string, or ``None`` with the reason it was dropped (one of the ``DROP_*``)."""

    text: str | None
    reason: str | None = None


def lemmatize_verb(word: str) -> str:
    """Third person singular -> base form ("picks" -> "pick", "carries" -> "carry").

    Words that are not third-person forms come back unchanged ("press", "pick", "focus"), so it
    is safe to call on a verb whose form is unknown.
    """
    w = word.lower()
    if w in _IRREGULAR_VERBS:
        return _IRREGULAR_VERBS[w]
    if len(w) < 3 or not w.endswith("s") or w.endswith(("ss", "us", "is")):
        return w
    if w.endswith("ies") and len(w) > 4:  # carries, empties (but "dies", "ties" are irregular)
        return w[:-3] + "y"
    if w.endswith(("sses", "xes", "zzes", "ches", "shes", "oes")):  # presses, fixes, washes, goes
        return w[:-2]
    return w[:-1]  # picks, places, moves, plays


def _normalise(text: str) -> str:
    return _TRAILING_PUNCT.sub("", " ".join(_CONTROL.sub(" ", text).lower().split()))


def _lemmatize_first_verb(text: str) -> str:
    words = text.split(" ")
    for i, word in enumerate(words):
        if word in _ADVERBS or (word.endswith("ly") and len(word) > 4):
            continue
        words[i] = lemmatize_verb(word)
        break
    return " ".join(words)


def clean_narration(text: str | None) -> CleanedNarration:
    """One narration (or manifest text) -> task string, following the module's rules."""
    normalised = _normalise(text or "")
    if not normalised:
        return CleanedNarration(None, DROP_EMPTY)
    if "#unsure" in normalised:
        return CleanedNarration(None, DROP_UNSURE)
    if normalised.startswith("#summary"):
        return CleanedNarration(None, DROP_SUMMARY)
    if normalised.startswith("#o") and not normalised[2:3].isalnum():
        return CleanedNarration(None, DROP_OTHER_PERSON)

    body = _LEADING_TAG_C.sub("", normalised)
    tagged = body != normalised
    without_subject = _LEADING_SUBJECT_C.sub("", body)
    if tagged or without_subject != body:
        body = _lemmatize_first_verb(without_subject)
        body = _POSSESSIVE_BODY_PART.sub("the ", body)
    body = _normalise(body)
    if not body:
        return CleanedNarration(None, DROP_EMPTY)
    return CleanedNarration(body)
