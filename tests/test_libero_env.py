"""--env.type=arvrm_libero: LeRobot's LIBERO env whose reward counts the goal's subgoals reached in order.

The rule itself runs everywhere; the env needs LIBERO's own venv (``make test-libero``).
"""

import numpy as np
import pytest

from lerobot_arvrm.envs.libero_env import ArvrmLiberoEnvConfig, chained_subgoals


def counts(steps: list[list[bool]]) -> list[int]:
    reached, out = 0, []
    for holds in steps:
        reached = chained_subgoals(reached, holds)
        out.append(reached)
    return out


def test_subgoals_count_in_the_goals_order():
    assert counts([[False, False], [True, False], [True, True]]) == [0, 1, 2]
    # the second predicate alone does not count until the first has
    assert counts([[False, True], [False, True], [True, True]]) == [0, 0, 2]


def test_a_subgoal_undone_later_stays_counted():
    assert counts([[True, False, False], [False, False, False], [False, True, False]]) == [1, 1, 2]


def test_a_subgoal_reached_early_counts_only_if_it_still_holds_when_its_turn_comes():
    assert counts([[False, True], [True, False], [True, False]]) == [0, 1, 1]


def test_the_config_is_lerobots_libero_config_under_its_own_type():
    from lerobot.envs.configs import EnvConfig, LiberoEnv

    config = ArvrmLiberoEnvConfig(task="libero_10")
    assert EnvConfig.get_choice_class("arvrm_libero") is ArvrmLiberoEnvConfig and isinstance(config, LiberoEnv)
    assert config.gym_kwargs == LiberoEnv(task="libero_10").gym_kwargs


@pytest.mark.libero
@pytest.mark.slow
def test_a_rollout_that_puts_one_of_two_objects_in_the_basket_scores_one_subgoal_and_no_success():
    """libero_10 task 0, "put both the alphabet soup and the tomato sauce in the basket": the
    objects are moved into the basket through the simulator's state, the robot holds still."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    from lerobot.envs.libero import get_libero_dummy_action

    vec = ArvrmLiberoEnvConfig(task="libero_10", task_ids=[0]).create_envs(n_envs=1)["libero_10"][0]
    try:
        vec.reset(seed=[0])
        problem = vec.envs[0].unwrapped._env.env
        assert [s[1] for s in problem.parsed_problem["goal_state"]] == ["alphabet_soup_1", "tomato_sauce_1"]
        hold_still = np.asarray(get_libero_dummy_action(), dtype=np.float32)[None]

        def settle(steps=15):
            for _ in range(steps):
                _, reward, terminated, _, info = vec.step(hold_still)
                if terminated[0]:
                    break
            return reward[0], info

        def put_in_basket(name):
            basket = problem.sim.data.get_joint_qpos("basket_1_joint0")
            qpos = problem.sim.data.get_joint_qpos(f"{name}_joint0").copy()
            qpos[:2], qpos[2] = basket[:2], basket[2] + 0.06
            problem.sim.data.set_joint_qpos(f"{name}_joint0", qpos)
            problem.sim.forward()

        reward, info = settle(3)
        assert reward == 0 and info["subgoals_total"][0] == 2
        put_in_basket("alphabet_soup_1")
        reward, info = settle()
        assert reward == 1 and info["subgoals"][0] == 1 and not info["is_success"][0]
        put_in_basket("tomato_sauce_1")
        reward, info = settle()
        assert reward == 2 and info["is_success"][0]
    finally:
        vec.close()


@pytest.mark.libero
@pytest.mark.slow
def test_lerobot_eval_reports_the_subgoals_of_an_arvrm_checkpoint_on_libero(tiny_vit_dir, tmp_path):
    """lerobot-eval --env.type=arvrm_libero runs an arvrm checkpoint over LIBERO's layout (two 32 px
    cameras, 8-D state, 7-D action) and writes each episode's max_rewards, the subgoal count (an
    untrained policy reaches none in 8 steps: the count itself is pinned by the test above)."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    import json

    import torch
    from cli import run_cli
    from conftest import small_config
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_arvrm import ARVRMPolicy, make_arvrm_pre_post_processors

    config = small_config(tiny_vit_dir, cameras=("observation.images.image", "observation.images.image2"))
    config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (8,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    stats = {key: {"mean": torch.zeros(n), "std": torch.ones(n)} for key, n in (("observation.state", 8), ("action", 7))}
    checkpoint = tmp_path / "checkpoint"
    ARVRMPolicy(config).save_pretrained(checkpoint)
    for pipeline in make_arvrm_pre_post_processors(config, dataset_stats=stats):
        pipeline.save_pretrained(checkpoint)
    out = tmp_path / "eval"
    run_cli(
        "lerobot-eval", f"--policy.path={checkpoint}", "--env.type=arvrm_libero", "--env.task=libero_10",
        "--env.task_ids=[0]", "--env.observation_height=32", "--env.observation_width=32", "--env.episode_length=8",
        "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out}", timeout=900,
    )  # fmt: skip
    info = json.loads((out / "eval_info.json").read_text())
    (task,) = info["per_task"]
    assert task["task_group"] == "libero_10" and len(task["metrics"]["max_rewards"]) == 1
    assert task["metrics"]["max_rewards"][0] in (0.0, 1.0, 2.0)


class FakeProblem:
    def __init__(self, goal):
        self.parsed_problem = {"goal_state": goal}


def test_the_expert_takes_the_goals_pick_and_place_predicates_in_order_and_refuses_the_rest():
    from lerobot_arvrm.envs.libero_expert import UnsupportedGoal, goal_steps

    goal = [["In", "alphabet_soup_1", "basket_1_contain_region"], ["on", "butter_1", "plate_1"]]
    assert goal_steps(FakeProblem(goal)) == [("alphabet_soup_1", "basket_1_contain_region"), ("butter_1", "plate_1")]
    with pytest.raises(UnsupportedGoal, match="Open"):
        goal_steps(FakeProblem([["Open", "wooden_cabinet_1_top_region"]]))


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.parametrize(
    "suite, task_id, init_states",
    [("libero_object", 0, (0, 1)), ("libero_object", 7, (0,)), ("libero_object", 1, (1,)), ("libero_10", 0, (0,))],
    ids=["alphabet soup into the basket", "milk, a tall carton, into the basket",
         "cream cheese, a flat box beside a tall can: across its width, off its centre", "two objects into the basket, in turn"],
)
def test_the_scripted_expert_solves_pick_and_place_tasks_from_fixed_init_states(suite, task_id, init_states):
    """From LIBERO's init states, every action inside the action space; libero_10 task 0 is a
    two-step task (the alphabet soup, then the tomato sauce), so its two subgoals are counted too."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    from lerobot_arvrm.envs.libero_expert import PickPlaceExpert

    vec = ArvrmLiberoEnvConfig(task=suite, task_ids=[task_id], observation_height=32, observation_width=32).create_envs(
        n_envs=1
    )[suite][task_id]
    try:
        env = vec.envs[0].unwrapped
        for init_state in init_states:
            env.init_state_id = init_state  # LeRobot's env takes its init states in turn; pin which
            vec.reset(seed=[init_state])
            problem = env._env.env
            expert = PickPlaceExpert()
            expert.reset(problem)
            subgoals = []
            for _ in range(env._max_episode_steps):
                action = expert.act(problem)
                assert vec.single_action_space.contains(action)
                _, _, terminated, _, info = vec.step(action[None])
                if not subgoals or subgoals[-1] != info["subgoals"][0]:
                    subgoals.append(int(info["subgoals"][0]))
                if terminated[0]:
                    break
            assert info["is_success"][0], f"init state {init_state}: the expert ended at {expert.phase!r}"
            assert subgoals == list(range(len(expert.steps) + 1)), f"the subgoals were reached one at a time: {subgoals}"
    finally:
        vec.close()


@pytest.mark.libero
@pytest.mark.parametrize("use_async_envs", [False, True])
def test_the_vector_envs_are_the_kind_lerobots_libero_config_builds(use_async_envs):
    """Async ones lazy, in forkserver workers, frozen at episode end, as LeRobot's own libero env's."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    from lerobot.envs.configs import LiberoEnv

    ours = ArvrmLiberoEnvConfig(task="libero_object", task_ids=[0]).create_envs(n_envs=2, use_async_envs=use_async_envs)
    lerobots = LiberoEnv(task="libero_object", task_ids=[0]).create_envs(n_envs=2, use_async_envs=use_async_envs)
    assert type(ours["libero_object"][0]) is type(lerobots["libero_object"][0])


@pytest.mark.libero
def test_the_corpus_shows_the_basket_tasks_and_their_instructions_find_their_own_motion():
    """Every libero_object task and libero_10's "put both ... in the basket" tasks map onto a corpus
    task of their motion (read from LIBERO's own BDDL goals). Within the policy's default language
    margin, each task's LIBERO instruction finds narrations of putting in, not of taking out, and
    the best of them names the task's (first) grocery as LIBERO words it."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    import torch
    import torch.nn.functional as F
    from libero.libero import benchmark

    from lerobot_arvrm.configuration_arvrm import ARVRMConfig
    from lerobot_arvrm.envs.libero_expert import UnsupportedGoal, goal_steps_of_bddl
    from corpus_narrations import demo_text_encoder, narrations_by_action

    from lerobot_arvrm.human.corpus import LIBERO_TASKS, libero_corpus_task

    performs = narrations_by_action(LIBERO_TASKS, 10)
    texts = sorted(performs)
    encoder = demo_text_encoder()
    margin = ARVRMConfig().retrieval_language_margin
    shown = {}
    with torch.no_grad():
        narrations = F.normalize(encoder(texts).float(), dim=-1)
        for suite_name in ("libero_object", "libero_10"):
            suite = benchmark.get_benchmark_dict()[suite_name]()
            for task_id in range(suite.n_tasks):
                try:
                    steps = goal_steps_of_bddl(suite.get_task_bddl_file_path(task_id))
                except UnsupportedGoal:
                    continue
                shown[suite_name, task_id] = corpus_task = libero_corpus_task(steps)
                if corpus_task not in LIBERO_TASKS:
                    continue
                language = narrations @ F.normalize(encoder([suite.get_task(task_id).language]).float(), dim=-1)[0]
                within = [texts[i] for i in (language >= language.max() - margin).nonzero().squeeze(1).tolist()]
                assert all(performs[t] == {"basket-place"} for t in within), (suite_name, task_id, within)
                grocery = steps[0][0].rsplit("_", 1)[0].replace("_", " ")
                assert grocery in texts[int(language.argmax())], (suite_name, task_id, texts[int(language.argmax())])
    assert {k: v for k, v in shown.items() if k[0] == "libero_object"} == {("libero_object", i): "basket-place" for i in range(10)}
    assert [i for (suite, i), v in shown.items() if suite == "libero_10" and v == "basket-place-two"] == [0, 1, 7]
