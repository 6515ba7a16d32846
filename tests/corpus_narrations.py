"""The generated corpus's narrations, cleaned as arvrm-convert-human cleans them, and the text
encoder the demo trains with: what the language-margin tests embed."""

import json


def narrations_by_action(tasks, videos_per_task: int, seed: int = 0) -> dict[str, set[str]]:
    """{cleaned narration: the ``performs`` of every action it narrates} over ``videos_per_task``
    videos of each of ``tasks`` (``arvrm-make-human-corpus --seed``), both narration passes."""
    from lerobot_arvrm.human.corpus import draw_video_spec
    from lerobot_arvrm.human.narration import clean_narration

    performs: dict[str, set[str]] = {}
    for task in tasks:
        for variant in range(videos_per_task):
            spec = draw_video_spec(task, variant, seed=seed)
            for entries in spec.narrations.values():
                for action, (_, raw) in zip(spec.actions, entries, strict=True):
                    if (text := clean_narration(raw).text) is not None:
                        performs.setdefault(text, set()).add(action.performs)
    return performs


def demo_text_encoder():
    """The small CPU config's frozen text encoder (ARVRMConfig's default is a hub model; this one is in a wheel)."""
    from lerobot_arvrm.model.encoders import FrozenTextEncoder
    from lerobot_arvrm.pipeline import SMALL_CPU_CONFIG

    return FrozenTextEncoder(json.loads(SMALL_CPU_CONFIG.read_text())["policy"]["text_encoder"])
