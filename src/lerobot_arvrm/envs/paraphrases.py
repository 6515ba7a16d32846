"""Held-out instructions for the "unseen instruction" evaluation (``--env.instruction_set=paraphrase``).

The paper evaluates a policy on instructions it never saw during training. Our training data uses
exactly one instruction per Meta-World task, :func:`training_instruction`: LeRobot's
``TASK_DESCRIPTIONS`` text, except where LeRobot gives two tasks one text (``push-v3`` and
``push-back-v3`` are both "Push the puck to a goal"; :data:`TRAINING_OVERRIDES`), since a
language-conditioned policy could not tell them apart. ``arvrm-collect-metaworld`` writes it and
``--env.instruction_set=train`` shows it. ``PARAPHRASES`` holds four hand-written rewordings for each of the
50 Meta-World v3 tasks. They describe the same goal in other words (synonyms, word order, a little
more or less detail) and meet these rules, which ``tests/test_paraphrases.py`` checks:

* none of them equals any task's training instruction, ignoring case, spacing and punctuation;
* none of them is a narration the human-corpus generator writes (``human.corpus.scenes``), raw or
  cleaned, so the instruction is unseen by stage 1 and by retrieval's texts as well;
* each paraphrase belongs to one task only, so it still names the task unambiguously.

Which paraphrase an episode gets depends only on its reset seed (:func:`paraphrase_for_seed`), so
evaluations are reproducible, and ``lerobot-eval``'s consecutive seeds (1000, 1001, ...) use every
paraphrase of a task equally often.

This module is pure data plus small functions; it must not import Meta-World or LeRobot's
Meta-World env at import time (the plugin imports ``lerobot_arvrm.envs`` on every LeRobot CLI
start): :func:`training_instruction` reads LeRobot's texts when it is called.
"""

from __future__ import annotations

__all__ = [
    "INSTRUCTION_SETS",
    "PARAPHRASES",
    "TRAINING_OVERRIDES",
    "paraphrase_for_seed",
    "paraphrases_of",
    "task_of_instruction",
    "training_instruction",
]

#: Values of ``--env.instruction_set``: ``train`` gives :func:`training_instruction` (the training
#: data's), ``paraphrase`` one of ``PARAPHRASES[task]``.
INSTRUCTION_SETS = ("train", "paraphrase")

#: Training instructions that replace LeRobot's text of a task, which it shares with another task.
TRAINING_OVERRIDES: dict[str, str] = {"push-back-v3": "Push the puck back to a goal"}

PARAPHRASES: dict[str, tuple[str, ...]] = {
    "assembly-v3": (
        "Grab the nut and slide it down over the peg",
        "Lift the ring-shaped nut and fit it onto the peg",
        "Put the nut on the peg",
        "Take the nut and assemble it onto the peg",
    ),
    "basketball-v3": (
        "Put the ball through the hoop",
        "Pick up the basketball and drop it in the hoop",
        "Score a basket with the ball",
        "Lift the ball and dunk it into the net",
    ),
    "bin-picking-v3": (
        "Move the puck from the first bin to the other bin",
        "Pick the puck out of its bin and drop it into the second bin",
        "Transfer the puck between the two bins",
        "Take the puck from one container and put it in the other",
    ),
    "box-close-v3": (
        "Put the lid on the box",
        "Pick up the lid and cover the box",
        "Close the box by placing its lid on top",
        "Grab the box lid and shut the box",
    ),
    "button-press-topdown-v3": (
        "Push the button down from above",
        "Press down on the button from overhead",
        "Hit the button vertically from the top",
        "Lower the gripper onto the button and push it",
    ),
    "button-press-topdown-wall-v3": (
        "Reach over the wall and press the button from above",
        "Get around the wall and push the button down from the top",
        "Press the button from overhead, avoiding the wall",
        "Go past the wall and push down on the button",
    ),
    "button-press-v3": (
        "Push the button in",
        "Press the button on the front of the box",
        "Poke the button horizontally",
        "Push the button forward until it clicks",
    ),
    "button-press-wall-v3": (
        "Get around the wall and push the button",
        "Avoid the wall and press the button in",
        "Go past the wall and press the button",
        "Press the button that is behind the wall",
    ),
    "coffee-button-v3": (
        "Press the coffee machine's button",
        "Push the button on the espresso machine",
        "Start the coffee machine by pressing its button",
        "Hit the button of the coffee maker",
    ),
    "coffee-pull-v3": (
        "Drag the mug out from under the coffee machine",
        "Take the cup away from the coffee machine",
        "Pull the cup out of the coffee maker",
        "Slide the mug away from the espresso machine",
    ),
    "coffee-push-v3": (
        "Slide the mug under the coffee machine",
        "Push the cup beneath the coffee maker's spout",
        "Move the mug into the coffee machine",
        "Shove the cup under the espresso machine",
    ),
    "dial-turn-v3": (
        "Turn the dial half a full turn",
        "Spin the knob by 180 degrees",
        "Twist the dial around halfway",
        "Rotate the knob half a revolution",
    ),
    "disassemble-v3": (
        "Lift the nut off the peg",
        "Take the nut off of the peg",
        "Remove the nut from the peg",
        "Pull the ring up and off the peg",
    ),
    "door-close-v3": (
        "Swing the hinged door until it is shut",
        "Swing the door closed",
        "Push the hinged door shut",
        "Close the open door",
    ),
    "door-lock-v3": (
        "Turn the lock clockwise to lock the door",
        "Lock the door by twisting the knob to the right",
        "Rotate the door lock clockwise",
        "Engage the lock on the door",
    ),
    "door-open-v3": (
        "Pull the door open",
        "Swing the hinged door open",
        "Open the door by its handle",
        "Pull on the door handle to open it",
    ),
    "door-unlock-v3": (
        "Turn the lock counterclockwise to unlock the door",
        "Unlock the door by twisting the knob to the left",
        "Rotate the door lock anticlockwise",
        "Release the lock on the door",
    ),
    "hand-insert-v3": (
        "Put the gripper into the hole",
        "Stick the hand down into the hole",
        "Move the gripper inside the hole in the table",
        "Lower the hand into the opening",
    ),
    "drawer-close-v3": (
        "Shut the drawer",
        "Push the drawer all the way in",
        "Slide the drawer back in",
        "Close the open drawer",
    ),
    "drawer-open-v3": (
        "Pull the drawer out",
        "Slide the drawer open",
        "Pull the drawer open by its handle",
        "Open up the drawer",
    ),
    "faucet-open-v3": (
        "Turn the faucet counterclockwise",
        "Open the tap by rotating it to the left",
        "Twist the faucet handle anticlockwise",
        "Turn on the faucet",
    ),
    "faucet-close-v3": (
        "Turn the faucet clockwise",
        "Close the tap by rotating it to the right",
        "Twist the faucet handle clockwise",
        "Turn off the faucet",
    ),
    "hammer-v3": (
        "Drive the nail into the wall with the hammer",
        "Pick up the hammer and hit the nail",
        "Use the hammer to knock the nail in",
        "Hammer the peg into the wall",
    ),
    "handle-press-side-v3": (
        "Push the handle down from the side",
        "Press down on the handle sideways",
        "Press the side handle downward",
        "Lower the handle from the side",
    ),
    "handle-press-v3": (
        "Push the handle down",
        "Press down on the handle",
        "Press the handle downward",
        "Lower the handle by pressing on it",
    ),
    "handle-pull-side-v3": (
        "Lift the handle up from the side",
        "Pull the side handle upward",
        "Raise the handle sideways",
        "Pull up on the handle from the side",
    ),
    "handle-pull-v3": (
        "Lift the handle up",
        "Pull the handle upward",
        "Raise the handle",
        "Pull up on the handle",
    ),
    "lever-pull-v3": (
        "Pull the lever down by a quarter turn",
        "Rotate the lever 90 degrees downward",
        "Lower the lever",
        "Pull down on the lever",
    ),
    "peg-insert-side-v3": (
        "Push the peg into the hole from the side",
        "Insert the peg horizontally into the hole",
        "Slide the peg sideways into the slot",
        "Pick up the peg and put it into the side hole",
    ),
    "pick-place-wall-v3": (
        "Pick up the puck, go over the wall and put it down at the goal",
        "Grab the puck and carry it past the wall to the target",
        "Move the puck over the wall to the goal",
        "Lift the puck around the wall and place it at the target",
    ),
    "pick-out-of-hole-v3": (
        "Lift the puck out of the hole",
        "Take the puck out of the hole",
        "Pull the puck up out of the hole",
        "Grab the puck in the hole and raise it",
    ),
    "reach-v3": (
        "Move the gripper to the goal",
        "Put the hand at the target position",
        "Go to the target location",
        "Move the end effector to the goal point",
    ),
    "push-back-v3": (
        "Push the puck backwards to the goal",
        "Slide the puck back toward the target",
        "Shove the puck back to the goal position",
        "Move the puck backward to the target by pushing it",
    ),
    "push-v3": (
        "Slide the puck to the target",
        "Shove the puck to the goal position",
        "Push the puck over to the target",
        "Move the puck to the goal by pushing it",
    ),
    "pick-place-v3": (
        "Pick up the puck and put it at the goal",
        "Grab the puck and place it on the target",
        "Lift the puck and set it down at the goal position",
        "Carry the puck to the target",
    ),
    "plate-slide-v3": (
        "Guide the plate into the cabinet",
        "Slide the plate into the cabinet's slot",
        "Move the plate into the cabinet by sliding it",
        "Shove the plate into the cabinet",
    ),
    "plate-slide-side-v3": (
        "Push the plate into the cabinet from the side",
        "Slide the plate sideways into the cabinet",
        "Move the plate into the cabinet with a side push",
        "Shove the plate into the cabinet sideways",
    ),
    "plate-slide-back-v3": (
        "Draw the plate back out from the cabinet",
        "Slide the plate back out of the cabinet",
        "Retrieve the plate from inside the cabinet",
        "Drag the plate out of the cabinet",
    ),
    "plate-slide-back-side-v3": (
        "Pull the plate out of the cabinet sideways",
        "Slide the plate out of the cabinet to the side",
        "Take the plate out of the cabinet from the side",
        "Drag the plate sideways out of the cabinet",
    ),
    "peg-unplug-side-v3": (
        "Pull the peg out sideways",
        "Unplug the peg to the side",
        "Remove the peg from its hole sideways",
        "Pull the plug out horizontally",
    ),
    "soccer-v3": (
        "Kick the ball into the goal",
        "Push the soccer ball into the net",
        "Score a goal with the ball",
        "Shoot the ball into the goal",
    ),
    "stick-push-v3": (
        "Pick up the stick and use it to push the box",
        "Grab the stick and shove the box with it",
        "Push the box using the stick as a tool",
        "Hold the stick and push the box forward with it",
    ),
    "stick-pull-v3": (
        "Pick up the stick and use it to pull the box",
        "Grab the stick and drag the box with it",
        "Pull the box using the stick as a tool",
        "Hold the stick and pull the box back with it",
    ),
    "push-wall-v3": (
        "Get around the wall and push the puck to the goal",
        "Push the puck past the wall to the target",
        "Slide the puck around the wall to the goal",
        "Avoid the wall and push the puck to the target",
    ),
    "reach-wall-v3": (
        "Reach over the wall to the goal",
        "Move the gripper past the wall to the target",
        "Get around the wall and go to the goal position",
        "Avoid the wall and move the hand to the target",
    ),
    "shelf-place-v3": (
        "Put the puck on the shelf",
        "Pick up the puck and set it on the shelf",
        "Place the puck onto the shelf",
        "Lift the puck up onto the shelf",
    ),
    "sweep-into-v3": (
        "Push the puck into the hole",
        "Sweep the puck into the opening",
        "Slide the puck into the hole in the table",
        "Brush the puck into the hole",
    ),
    "sweep-v3": (
        "Push the puck off the edge of the table",
        "Sweep the puck off the table's edge",
        "Slide the puck off the table",
        "Brush the puck off the table",
    ),
    "window-open-v3": (
        "Push the window pane aside to open it",
        "Open up the sliding window",
        "Push the window open sideways",
        "Slide the window pane to open it",
    ),
    "window-close-v3": (
        "Push the window pane back to close it",
        "Close the sliding window",
        "Push the window shut sideways",
        "Slide the window pane to close it",
    ),
}


def training_instruction(task: str) -> str:
    """A Meta-World task's training instruction (``reach-v3``; ``metaworld-`` prefix allowed)."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    name = task.removeprefix("metaworld-")
    return TRAINING_OVERRIDES.get(name) or TASK_DESCRIPTIONS[name]


def task_of_instruction(text: str) -> str:
    """The Meta-World task (``drawer-open-v3``) whose training instruction is ``text``.

    Raises:
        KeyError: ``text`` is no task's training instruction.
    """
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    for task in TASK_DESCRIPTIONS:
        if training_instruction(task) == text:
            return task
    raise KeyError(
        f"{text!r} is not the training instruction of a Meta-World task (lerobot.envs.metaworld.TASK_DESCRIPTIONS, "
        "with lerobot_arvrm.envs.paraphrases.TRAINING_OVERRIDES)."
    )


def paraphrases_of(task: str) -> tuple[str, ...]:
    """The held-out instructions of a Meta-World task (``reach-v3``; ``metaworld-`` prefix allowed).

    Raises:
        KeyError: for a task without paraphrases; the message lists the known tasks.
    """
    name = task.removeprefix("metaworld-")
    try:
        return PARAPHRASES[name]
    except KeyError:
        raise KeyError(
            f"No paraphrases for Meta-World task {task!r} in lerobot_arvrm.envs.paraphrases.PARAPHRASES; "
            f"known tasks: {', '.join(sorted(PARAPHRASES))}."
        ) from None


def paraphrase_for_seed(task: str, seed: int) -> str:
    """The paraphrase an episode reset with ``seed`` gets: ``paraphrases_of(task)[seed % n]``.

    A plain modulo (rather than a hash) makes consecutive evaluation seeds cycle through all
    paraphrases, so with ``n_episodes`` a multiple of ``n`` each one is used equally often.
    """
    options = paraphrases_of(task)
    return options[int(seed) % len(options)]
