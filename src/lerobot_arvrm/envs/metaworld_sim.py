"""The gymnasium env behind ``--env.type=arvrm_metaworld``: LeRobot's ``MetaworldEnv``, re-rendered.

``ArvrmMetaworldGymEnv`` subclasses ``lerobot.envs.metaworld.MetaworldEnv`` and only changes how the
underlying Meta-World env renders (resolution, shadows); observation formatting, reset/seeding, step,
success and termination are LeRobot's own code. Two additions for data collection, both off by
default so that the env behaves exactly like LeRobot's:

* ``reset_on_success=True`` (LeRobot's behaviour: ``step`` calls ``reset()`` when the task succeeds).
  The collector passes ``False`` so that it can keep stepping a few frames past the first success.
* ``last_raw_obs``: the full 39-d Meta-World state vector behind the latest observation (what the
  scripted experts in ``metaworld.policies`` need; LeRobot only exposes its first 4 entries).

One addition for evaluation, also off by default (``instruction_set="train"``):

* ``instruction_set="paraphrase"`` replaces ``task_description`` (LeRobot's instruction, which
  ``lerobot-eval`` feeds the policy as ``task``) by a held-out paraphrase from
  ``lerobot_arvrm.envs.paraphrases``: from construction on it is one of the task's paraphrases,
  and every ``reset(seed=s)`` sets it to ``paraphrase_for_seed(task, s)``. A reset without a seed
  (LeRobot's own reset inside ``step`` on success, Gymnasium's autoreset) keeps the current one, so
  an episode's instruction depends only on the seed it was started with.

The class is created on first access (PEP 562 module ``__getattr__``) because defining it requires
importing ``lerobot.envs.metaworld``, which imports ``metaworld``/``mujoco``; this keeps every module
of ``lerobot_arvrm.envs`` importable (``--env.discover_packages_path`` imports all of them) when the
optional Meta-World extra is not installed. Pickling works by reference
(``lerobot_arvrm.envs.metaworld_sim.ArvrmMetaworldGymEnv``), as for a normal class.
"""

from __future__ import annotations

from typing import Any

__all__ = ["ArvrmMetaworldGymEnv", "make_gym_env"]


def _build_class():
    import numpy as np
    from lerobot.envs import metaworld as lerobot_metaworld

    from .paraphrases import INSTRUCTION_SETS, paraphrase_for_seed, paraphrases_of, training_instruction

    class ArvrmMetaworldGymEnv(lerobot_metaworld.MetaworldEnv):
        """LeRobot's Meta-World env rendering ``observation_height x observation_width`` frames.

        Args:
            task: single Meta-World task, e.g. ``reach-v3`` (``metaworld-`` prefix allowed).
            camera_name: Meta-World camera (``corner2`` as LeRobot).
            obs_type: ``pixels_agent_pos`` or ``pixels``.
            render_mode: ``rgb_array``.
            observation_width, observation_height: rendered image size (default 128x128).
            shadows: keep MuJoCo shadows (LeRobot's look, ~3-4x slower on CPU). Default off.
            reset_on_success: LeRobot resets the env inside ``step`` on success (default True).
            instruction_set: ``train`` (``paraphrases.training_instruction``: LeRobot's
                ``task_description`` unless two tasks share it) or ``paraphrase`` (a held-out
                paraphrase chosen from the reset seed).
        """

        def __init__(
            self,
            task: str,
            camera_name: str = "corner2",
            obs_type: str = "pixels_agent_pos",
            render_mode: str = "rgb_array",
            observation_width: int = 128,
            observation_height: int = 128,
            shadows: bool = False,
            reset_on_success: bool = True,
            instruction_set: str = "train",
        ):
            if instruction_set not in INSTRUCTION_SETS:
                raise ValueError(
                    f"instruction_set={instruction_set!r} is not one of {INSTRUCTION_SETS} "
                    "(--env.instruction_set of --env.type=arvrm_metaworld)."
                )
            super().__init__(
                task=task,
                camera_name=camera_name,
                obs_type=obs_type,
                render_mode=render_mode,
                observation_width=observation_width,
                observation_height=observation_height,
                visualization_width=observation_width,
                visualization_height=observation_height,
            )
            self.shadows = bool(shadows)
            self.reset_on_success = bool(reset_on_success)
            self.last_raw_obs: np.ndarray | None = None
            self._in_step = False
            self.instruction_set = instruction_set
            # Replace LeRobot's text right away: a paraphrase run must never show a training
            # instruction, and LeRobot's text is not distinct for every task.
            if instruction_set == "paraphrase":
                self.task_description = paraphrases_of(self.task)[0]
            else:
                self.task_description = training_instruction(self.task)

        def _ensure_env(self) -> None:
            if self._env is not None:
                return
            super()._ensure_env()  # LeRobot's construction: MT1 task, corner2 patch, seeded resets
            env = self._env
            w, h = int(self.observation_width), int(self.observation_height)
            model = env.model
            # The offscreen framebuffer must be at least as large as the viewport.
            model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), w)
            model.vis.global_.offheight = max(int(model.vis.global_.offheight), h)
            if not self.shadows:
                # Read by MjrContext when the offscreen viewer is created, i.e. at the first render.
                model.vis.quality.shadowsize = 0
                model.light_castshadow[:] = 0
            renderer = env.mujoco_renderer
            if renderer._viewers:  # pragma: no cover - LeRobot's _ensure_env does not render
                raise RuntimeError("Meta-World env was rendered before its resolution could be set")
            # The viewer is created lazily from these at the first render().
            renderer.width, renderer.height = w, h
            env.width, env.height = w, h

        def _format_raw_obs(self, raw_obs):
            self.last_raw_obs = np.array(raw_obs, dtype=np.float64, copy=True)
            obs = super()._format_raw_obs(raw_obs)
            img = obs["pixels"]
            if img.shape != (self.observation_height, self.observation_width, 3):
                raise RuntimeError(
                    f"Meta-World rendered {img.shape}, expected "
                    f"{(self.observation_height, self.observation_width, 3)}"
                )
            return obs

        def step(self, action):
            self._in_step = True
            try:
                return super().step(action)
            finally:
                self._in_step = False

        def reset(self, seed: int | None = None, **kwargs):
            if self._in_step and not self.reset_on_success:
                # LeRobot's step() calls self.reset() on success and ignores its return value.
                return None
            if self.instruction_set == "paraphrase" and seed is not None:
                self.task_description = paraphrase_for_seed(self.task, seed)
            return super().reset(seed=seed, **kwargs)

    ArvrmMetaworldGymEnv.__module__ = __name__
    ArvrmMetaworldGymEnv.__qualname__ = "ArvrmMetaworldGymEnv"
    return ArvrmMetaworldGymEnv


def _get_class():
    cls = globals().get("ArvrmMetaworldGymEnv")
    if cls is None:
        cls = _build_class()
        globals()["ArvrmMetaworldGymEnv"] = cls
    return cls


def __getattr__(name: str) -> Any:
    if name == "ArvrmMetaworldGymEnv":
        return _get_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_gym_env(task: str, **kwargs: Any):
    """``ArvrmMetaworldGymEnv(task, **kwargs)`` (imports Meta-World on first use)."""
    return _get_class()(task=task, **kwargs)
