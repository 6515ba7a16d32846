"""Ego4D narrations -> task strings, and the reasons narrations are dropped."""

import pytest

from lerobot_arvrm.human.narration import (
    DROP_EMPTY,
    DROP_OTHER_PERSON,
    DROP_SUMMARY,
    DROP_UNSURE,
    clean_narration,
    lemmatize_verb,
)


@pytest.mark.parametrize(
    "raw, task",
    [
        ("#C C picks up a knife", "pick up a knife"),
        ("#C C opens the drawer with his left hand", "open the drawer with the left hand"),
        ("#C C washes her hands.", "wash the hands"),
        ("#c c   Carries the BOX  to the table!", "carry the box to the table"),
        ("#C C goes to the sink", "go to the sink"),
        ("#C C does the dishes", "do the dishes"),
        ("#C C has a cup in his right hand", "have a cup in the right hand"),
        ("#C C slowly presses the button", "slowly press the button"),
        ("#C C then turns the dial", "then turn the dial"),
        ("C places the cup on the shelf", "place the cup on the shelf"),  # untagged, subject C
        ("#C picks a spoon", "pick a spoon"),  # tagged, subject left out
        # "her" not before a body part may be another person: kept as is.
        ("#C C gives her the cup", "give her the cup"),
        # Plain instructions (manifests of other corpora) are only normalised.
        ("Push the button.", "push the button"),
        ("press the button", "press the button"),
    ],
)
def test_clean_narration(raw, task):
    assert clean_narration(raw).text == task
    assert clean_narration(raw).reason is None


@pytest.mark.parametrize(
    "raw, reason",
    [
        ("", DROP_EMPTY),
        ("   ", DROP_EMPTY),
        (None, DROP_EMPTY),
        ("#C C", DROP_EMPTY),
        ("#C C .", DROP_EMPTY),
        ("#unsure", DROP_UNSURE),
        ("#C C picks #unsure from the table", DROP_UNSURE),
        ("#C C picks up the #Unsure", DROP_UNSURE),
        ("#summary C cooks a meal in the kitchen", DROP_SUMMARY),
        ("#Summary C cleans", DROP_SUMMARY),
        ("#O a man X opens the door", DROP_OTHER_PERSON),
        ("#O person B picks a cup", DROP_OTHER_PERSON),
        ("#o woman Y talks", DROP_OTHER_PERSON),
    ],
)
def test_dropped_narrations_say_why(raw, reason):
    assert clean_narration(raw).text is None
    assert clean_narration(raw).reason == reason


@pytest.mark.parametrize(
    "third, base",
    [
        ("picks", "pick"), ("carries", "carry"), ("washes", "wash"), ("goes", "go"),
        ("does", "do"), ("has", "have"), ("is", "be"), ("touches", "touch"), ("fixes", "fix"),
        ("presses", "press"), ("buzzes", "buzz"), ("places", "place"), ("moves", "move"),
        ("plays", "play"), ("closes", "close"), ("uses", "use"), ("ties", "tie"),
        ("dries", "dry"), ("echoes", "echo"), ("focuses", "focus"),
        # Base forms stay as they are.
        ("press", "press"), ("pick", "pick"), ("focus", "focus"), ("toss", "toss"),
    ],
)  # fmt: skip
def test_lemmatize_verb(third, base):
    assert lemmatize_verb(third) == base
