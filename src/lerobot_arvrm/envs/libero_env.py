"""``--env.type=arvrm_libero``: LeRobot's LIBERO env, rewarding the goal's subgoals reached in order.

LIBERO's long tasks are conjunctions: libero_10's "put both the alphabet soup and the tomato sauce
in the basket" succeeds when both ``(In alphabet_soup_1 basket_1_contain_region)`` and ``(In
tomato_sauce_1 ...)`` hold. Success alone says nothing of an episode that got one of the two
there. This env is LeRobot 0.6.1's own LIBERO env (``--env.type=libero``: the same suites, tasks,
init states, cameras, 8-D state, 7-D action, ``LiberoProcessorStep`` and ``info["is_success"]``)
with one change: the reward of each step is the number of the goal's predicates reached in order
so far (``chained_subgoals``), read from LIBERO's own predicate checks (its problem env's
``_eval_predicate``, which its ``_check_success`` ANDs).

So ``lerobot-eval``'s ``max_rewards`` per episode, in ``eval_info.json``, is the episode's chained
subgoal count, CALVIN's "average length" in spirit (the mean over episodes), next to its success;
LIBERO's own reward (1 on success, else 0) is what ``--env.type=libero`` keeps. ``info`` gains
``subgoals`` (the count) and ``subgoals_total`` (the goal's predicates).

LIBERO runs in a venv of its own (``make libero-setup``): hf-libero needs ``mujoco < 3.4`` and
Meta-World's extra pins 3.8.1. This module imports no LIBERO code until envs are created.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
from lerobot.envs.configs import EnvConfig, LiberoEnv


def chained_subgoals(reached: int, holds: Sequence[bool]) -> int:
    """The goal's predicates reached in order, given the ``reached`` before this step and which
    predicates ``holds`` now (the goal's order, as its BDDL file lists them).

    Predicate i counts once predicates 0..i-1 have counted and it holds at that step or later, so
    a count never falls: a subgoal undone later stays counted (as a finished CALVIN subtask
    does), and one reached before the subgoals ahead of it counts as soon as they have, if it still
    holds then (putting the tomato sauce in the basket before the soup counts both).
    """
    while reached < len(holds) and holds[reached]:
        reached += 1
    return reached


def goal_predicates_holding(env) -> list[bool]:
    """Which of the goal's predicates hold in ``env`` (LeRobot's ``LiberoEnv``), by LIBERO's checks."""
    problem = env._env.env  # LeRobot's LiberoEnv -> LIBERO's OffScreenRenderEnv -> the BDDL problem env
    return [bool(problem._eval_predicate(state)) for state in problem.parsed_problem["goal_state"]]


class ChainedSubgoalReward(gym.Wrapper):
    """LeRobot's ``LiberoEnv`` whose reward is the ``chained_subgoals`` count after each step;
    ``info`` gains ``subgoals`` and ``subgoals_total``."""

    def reset(self, **kwargs):
        self._reached = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        observation, _, terminated, truncated, info = self.env.step(action)
        holds = goal_predicates_holding(self.env.unwrapped)
        self._reached = chained_subgoals(self._reached, holds)
        info.update(subgoals=self._reached, subgoals_total=len(holds))
        return observation, float(self._reached), terminated, truncated, info


def _wrapped(make_env):
    return lambda: ChainedSubgoalReward(make_env())


@EnvConfig.register_subclass("arvrm_libero")
@dataclass
class ArvrmLiberoEnvConfig(LiberoEnv):
    """LeRobot's ``libero`` env config (every field and default its own); the envs it creates
    reward the chained subgoal count (module docstring)."""

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        """``{suite: {task_id: VectorEnv}}`` as LeRobot's ``create_libero_envs`` builds them, each
        sub-env wrapped (``ChainedSubgoalReward``), in LeRobot's vector env of each kind."""
        from lerobot.envs.libero import create_libero_envs
        from lerobot.envs.utils import _LazyAsyncVectorEnv

        if self.task is None:
            raise ValueError("arvrm_libero requires a task (--env.task=libero_10, libero_object, ...)")
        asynchronous = use_async_envs and n_envs > 1

        def vector_env(factories):
            # The vector envs LeRobot's create_libero_envs builds itself: async ones lazily, in
            # forkserver workers, each sub-env frozen once its episode ends (so a finished sub-env is
            # not reset onto the next init state while the others run).
            wrapped = [_wrapped(make_env) for make_env in factories]
            if asynchronous:
                return _LazyAsyncVectorEnv(wrapped)
            return gym.vector.SyncVectorEnv(wrapped, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)

        return create_libero_envs(
            task=self.task,
            n_envs=n_envs,
            camera_name=self.camera_name,
            init_states=self.init_states,
            gym_kwargs=self.gym_kwargs,
            env_cls=vector_env,
            control_mode=self.control_mode,
            episode_length=self.episode_length,
            camera_name_mapping=self.camera_name_mapping,
            is_libero_plus=self.is_libero_plus,
        )
