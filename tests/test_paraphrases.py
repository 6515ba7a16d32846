"""--env.instruction_set=paraphrase: held-out instructions that never appear in training data."""

import os
import re
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

pytest.importorskip("metaworld")

import draccus  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402
from lerobot.envs.factory import make_env  # noqa: E402
from lerobot.envs.metaworld import TASK_DESCRIPTIONS  # noqa: E402

from lerobot_arvrm.envs.metaworld_env import ArvrmMetaworldEnvConfig  # noqa: E402
from lerobot_arvrm.envs.metaworld_sim import make_gym_env  # noqa: E402
from lerobot_arvrm.envs.paraphrases import (  # noqa: E402
    PARAPHRASES,
    paraphrase_for_seed,
    paraphrases_of,
    training_instruction,
)


def normalize(text: str) -> str:
    """Case, punctuation and spacing do not make an instruction new."""
    return " ".join(re.sub(r"[^\w\s]", " ", text.casefold()).split())


TRAINING = {normalize(t) for t in TASK_DESCRIPTIONS.values()} | {normalize(training_instruction(t)) for t in TASK_DESCRIPTIONS}
SEEDS = range(0, 5000, 7)


def test_all_50_tasks_have_at_least_3_distinct_paraphrases():
    assert len(TASK_DESCRIPTIONS) == 50
    assert set(PARAPHRASES) == set(TASK_DESCRIPTIONS)
    for task, options in PARAPHRASES.items():
        assert len(options) >= 3, task
        assert len({normalize(p) for p in options}) == len(options), task
        assert all(p.strip() == p and p for p in options), task


def test_no_paraphrase_is_a_training_instruction():
    for task, options in PARAPHRASES.items():
        for p in options:
            assert normalize(p) not in TRAINING, (task, p)


def test_each_paraphrase_names_one_task():
    owners: dict[str, str] = {}
    for task, options in PARAPHRASES.items():
        for p in options:
            assert owners.setdefault(normalize(p), task) == task, (p, task, owners[normalize(p)])


def test_choice_is_deterministic_per_seed_and_uses_every_paraphrase():
    for task in TASK_DESCRIPTIONS:
        chosen = [paraphrase_for_seed(task, s) for s in SEEDS]
        assert chosen == [paraphrase_for_seed(task, s) for s in SEEDS]
        assert all(normalize(c) not in TRAINING and c in PARAPHRASES[task] for c in chosen)
        # lerobot-eval's consecutive seeds (1000, 1001, ...) cycle through all paraphrases
        n = len(PARAPHRASES[task])
        assert {paraphrase_for_seed(task, 1000 + i) for i in range(n)} == set(PARAPHRASES[task])
    assert paraphrases_of("metaworld-reach-v3") == PARAPHRASES["reach-v3"]
    with pytest.raises(KeyError, match="No paraphrases for Meta-World task 'nope-v3'.*reach-v3"):
        paraphrases_of("nope-v3")


def test_config_option_parses_and_is_validated():
    @dataclass
    class Wrapper:
        env: EnvConfig

    cfg = draccus.parse(Wrapper, args=["--env.type=arvrm_metaworld", "--env.instruction_set=paraphrase"]).env
    assert cfg.instruction_set == "paraphrase" and cfg.gym_kwargs["instruction_set"] == "paraphrase"
    assert ArvrmMetaworldEnvConfig().instruction_set == "train"
    with pytest.raises(ValueError, match=r"--env.instruction_set='unseen' is not valid; use one of train, para"):
        ArvrmMetaworldEnvConfig(instruction_set="unseen")
    with pytest.raises(ValueError, match="instruction_set='unseen'"):
        make_gym_env("reach-v3", instruction_set="unseen")


def test_env_never_shows_a_training_instruction_for_any_task():
    """Before any reset (the env is only built, not simulated) and for seeded resets' choice."""
    for task in TASK_DESCRIPTIONS:
        # constructing does not build the MuJoCo scene (LeRobot defers that to the first reset)
        assert make_gym_env(task, instruction_set="paraphrase").task_description in PARAPHRASES[task], task
        assert make_gym_env(task).task_description == training_instruction(task)  # train mode


def test_reset_seed_sets_the_paraphrase_and_episodes_keep_it():
    env = make_gym_env("reach-v3", instruction_set="paraphrase", observation_width=32, observation_height=32)
    try:
        for seed in (5, 6, 7, 8, 5):
            env.reset(seed=seed)
            assert env.task_description == paraphrase_for_seed("reach-v3", seed)
        # resets without a seed (LeRobot's reset on success, Gymnasium's autoreset) keep it
        env.reset()
        assert env.task_description == paraphrase_for_seed("reach-v3", 5)
    finally:
        env.close()


def test_lerobot_eval_sees_paraphrases_through_the_vector_env():
    """What lerobot-eval's rollout reads: env.call("task_description") after reset(seed=[...])."""
    cfg = ArvrmMetaworldEnvConfig(
        task="push-v3", instruction_set="paraphrase", observation_height=32, observation_width=32
    )
    vec = make_env(cfg, n_envs=2)["push-v3"][0]
    try:
        vec.reset(seed=[1000, 1001])
        got = list(vec.call("task_description"))
        assert got == [paraphrase_for_seed("push-v3", 1000), paraphrase_for_seed("push-v3", 1001)]
        assert got[0] != got[1] and not {normalize(g) for g in got} & TRAINING
    finally:
        vec.close()


def test_collector_writes_training_instructions_even_from_a_paraphrasing_env(tmp_path, monkeypatch, capsys):
    """The dataset's task text is LeRobot's TASK_DESCRIPTIONS, never the env's task_description.

    The collector has no instruction option at all; even if its env were switched to paraphrases,
    the instruction it writes is unchanged.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import lerobot_arvrm.envs.metaworld_sim as sim
    from lerobot_arvrm.envs.metaworld_collect import CollectConfig, collect, main

    assert not [f for f in vars(CollectConfig()) if "instruction" in f or "paraphrase" in f]
    with pytest.raises(SystemExit):
        main(["--help"])
    help_text = capsys.readouterr().out
    assert "--episodes" in help_text and "instruction" not in help_text and "paraphrase" not in help_text

    built = []

    def paraphrasing_env(task, **kwargs):
        env = make_gym_env(task, **{**kwargs, "instruction_set": "paraphrase"})
        built.append(env)
        return env

    monkeypatch.setattr(sim, "make_gym_env", paraphrasing_env)
    root = tmp_path / "ds"
    collect(
        CollectConfig(tasks="reach-v3", episodes_per_task=1, resolution=32, root=root, video=False, progress=False)
    )
    assert built and built[0].task_description in PARAPHRASES["reach-v3"]  # the env did paraphrase
    ds = LeRobotDataset("local/metaworld", root=root)
    assert list(ds.meta.tasks.index) == [TASK_DESCRIPTIONS["reach-v3"]]


def test_every_task_has_its_own_training_instruction():
    """LeRobot gives push-v3 and push-back-v3 one text; the training set tells every task apart."""
    assert len({normalize(training_instruction(t)) for t in TASK_DESCRIPTIONS}) == len(TASK_DESCRIPTIONS)
    push, back = (make_gym_env(t).task_description for t in ("push-v3", "push-back-v3"))
    assert push == TASK_DESCRIPTIONS["push-v3"] and back != push
    assert training_instruction("metaworld-push-back-v3") == back


def test_collected_push_back_data_carries_the_envs_instruction(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_arvrm.envs.metaworld_collect import CollectConfig, collect

    root = tmp_path / "push_back"
    collect(CollectConfig(tasks="push-back-v3", episodes_per_task=1, resolution=32, root=root, repo_id="local/pb", video=False, progress=False))
    assert LeRobotDataset("local/pb", root=root)[0]["task"] == make_gym_env("push-back-v3").task_description


def test_no_paraphrase_is_a_narration_of_the_human_corpus():
    """The unseen-language column must be unseen by stage 1 and retrieval too: no paraphrase is a
    narration the corpus generator writes (raw or cleaned as arvrm-convert-human cleans it), at 30
    videos per task and three generator seeds."""
    from lerobot_arvrm.human.corpus.scenes import TASKS, draw_video_spec
    from lerobot_arvrm.human.narration import clean_narration

    narrations = set()
    for seed in (0, 1, 2):
        for task in TASKS:
            for variant in range(30):
                for entries in draw_video_spec(task, variant, seed=seed).narrations.values():
                    for _, raw in entries:
                        narrations.add(normalize(raw))
                        if (text := clean_narration(raw).text) is not None:
                            narrations.add(normalize(text))
    assert len(narrations) > 100  # the generator's phrasing is varied: the check is not vacuous
    shared = {p for ps in PARAPHRASES.values() for p in ps if normalize(p) in narrations}
    assert not shared, shared
