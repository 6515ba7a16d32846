"""The gymnasium env behind ``--env.type=arvrm_metaworld``: LeRobot's ``MetaworldEnv``, re-rendered.

``ArvrmMetaworldGymEnv`` subclasses ``lerobot.envs.metaworld.MetaworldEnv`` and only changes how the
underlying Meta-World env renders (resolution, shadows, anti-aliasing, reflections) and that it is
built from a per-process cache of the task's benchmark; observation formatting, reset/seeding, step,
success and termination are LeRobot's own code. Two additions for data collection, both off by
default so that the env behaves exactly like LeRobot's:

* ``reset_on_success=True`` (LeRobot's behaviour: ``step`` calls ``reset()`` when the task succeeds).
  The collector passes ``False`` so that it can keep stepping a few frames past the first success.
* ``last_raw_obs``: the full 39-d Meta-World state vector behind the latest observation (what the
  scripted experts in ``metaworld.policies`` need; LeRobot only exposes its first 4 entries).

Three additions for evaluation, all off by default (Meta-World's 500 steps, ``instruction_set="train"``,
``scene="train"``):

* ``max_episode_steps``: the episode is truncated (``truncated=True``) after that many steps, and
  ``_max_episode_steps`` (the step limit ``lerobot-eval``'s rollout reads) says the same. The
  config ``--env.type=arvrm_metaworld`` passes each task's cap (``episode_caps``).

* ``instruction_set="paraphrase"`` replaces ``task_description`` (LeRobot's instruction, which
  ``lerobot-eval`` feeds the policy as ``task``) by a held-out paraphrase from
  ``lerobot_arvrm.envs.paraphrases``: from construction on it is one of the task's paraphrases,
  and every ``reset(seed=s)`` sets it to ``paraphrase_for_seed(task, s)``. A reset without a seed
  (LeRobot's own reset inside ``step`` on success, Gymnasium's autoreset) keeps the current one, so
  an episode's instruction depends only on the seed it was started with.

* ``scene="unseen"`` renders the task in a look that training never saw (the "unseen scene"
  evaluation, the paper's ABC -> D in spirit): another table top (the floor's tile texture, tinted
  blue, in place of the wood), other colours for the floor and the table's rim, warmer lights
  shining straight down (Meta-World's come in at an angle; at an angle the tiles' shadows
  speckle), and four distractor objects on the table, clear of every MT10 task
  (:data:`UNSEEN_SCENE`). Every change is to what MuJoCo draws, never to what it simulates: the
  materials and lights are rendering-only fields of the model, and the distractors are extra
  geoms of the rendered scene (MuJoCo's ``mjvScene``), not bodies of the model, so they have no
  mass and no contacts, and leave the state, the reward and the success check as they are. The
  arm can pass through one; none stands where an MT10 task's objects, fixtures or expert paths come.

The class is created on first access (PEP 562 module ``__getattr__``) because defining it requires
importing ``lerobot.envs.metaworld``, which imports ``metaworld``/``mujoco``; this keeps every module
of ``lerobot_arvrm.envs`` importable (``--env.discover_packages_path`` imports all of them) when the
optional Meta-World extra is not installed. Pickling works by reference
(``lerobot_arvrm.envs.metaworld_sim.ArvrmMetaworldGymEnv``), as for a normal class.
"""

from __future__ import annotations

import functools
from typing import Any

__all__ = ["ArvrmMetaworldGymEnv", "SCENES", "UNSEEN_SCENE", "make_gym_env"]

#: Values of ``scene``: ``train`` is Meta-World's look (the training data's), ``unseen`` :data:`UNSEEN_SCENE`.
SCENES = ("train", "unseen")

#: What ``scene="unseen"`` changes. ``materials``: Meta-World's material name -> the RGBA that tints
#: it, and for ``table_wood`` the texture it takes instead of its own (``texture``, with its
#: ``texrepeat``); a material marked ``where_present`` is changed in the tasks whose model has it,
#: every other one must exist. ``lights``: every light's diffuse and ambient colour, and the direction each one
#: shines in, straight down (the lights stay where they are; lit at a slant, the tile texture's
#: shadows speckle when shadows are on). ``distractors``: rendered-only geoms (MuJoCo geom
#: type name, half-sizes in metres, the (x, y) of their centre in the world frame, RGBA), standing
#: on the table top there (5 cm higher in hand-insert and sweep-into), clear of every MT10 task's
#: objects and fixtures (3 cm or more at 25 eval seeds) and expert paths (5 cm or more):
#: ``tests/test_unseen_scene.py``.
UNSEEN_SCENE = {
    "materials": {
        "table_wood": {"rgba": (0.4, 0.55, 0.95, 1.0), "texture": "T_floor", "texrepeat": (6.0, 6.0)},
        "basic_floor": {"rgba": (0.35, 0.55, 0.35, 1.0)},
        "wall_metal": {"rgba": (0.95, 0.62, 0.42, 1.0), "where_present": True},  # the rim: hand-insert's and sweep-into's tables have none
    },
    "lights": {"diffuse": (0.46, 0.38, 0.28), "ambient": (0.08, 0.07, 0.06), "dir": (0.0, 0.0, -1.0)},
    "distractors": (
        {"type": "cylinder", "size": (0.035, 0.035, 0.05), "xy": (-0.6, 0.7), "rgba": (0.15, 0.35, 0.85, 1.0)},
        {"type": "box", "size": (0.05, 0.04, 0.03), "xy": (0.35, 0.3), "rgba": (0.95, 0.8, 0.1, 1.0)},
        {"type": "sphere", "size": (0.035, 0.035, 0.035), "xy": (0.2, 0.25), "rgba": (0.95, 0.45, 0.1, 1.0)},
        {"type": "box", "size": (0.06, 0.06, 0.02), "xy": (0.4, 0.45), "rgba": (0.8, 0.3, 0.8, 1.0)},
    ),
}


@functools.lru_cache(maxsize=64)  # one per Meta-World task at most (50 in MT50)
def _mt1_benchmark(task: str):
    """``metaworld.MT1(task, seed=42)``, LeRobot's benchmark for one task, built once per process.

    Each env takes its class and ``train_tasks[0]`` (a pickled task variant, unpickled by
    ``set_task``), so envs built from one benchmark share no state.
    """
    import metaworld

    return metaworld.MT1(task, seed=42)


def _build_class():
    import mujoco
    import numpy as np
    from lerobot.envs import metaworld as lerobot_metaworld

    from .paraphrases import INSTRUCTION_SETS, paraphrase_for_seed, paraphrases_of, training_instruction

    def apply_unseen_scene(model) -> None:
        """:data:`UNSEEN_SCENE`'s materials and lights written into ``model``: before the offscreen
        viewer is made, since MuJoCo's render context copies the materials' textures when it is made."""
        for name, change in UNSEEN_SCENE["materials"].items():
            material = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
            if material < 0 and change.get("where_present"):
                continue
            if material < 0:
                raise RuntimeError(f"scene='unseen': this Meta-World model has no material {name!r} to change")
            model.mat_rgba[material] = change["rgba"]
            if "texture" in change:
                texture = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, change["texture"])
                if texture < 0:
                    raise RuntimeError(f"scene='unseen': this Meta-World model has no texture {change['texture']!r}")
                model.mat_texid[material, mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture
                model.mat_texrepeat[material] = change["texrepeat"]
        lights = UNSEEN_SCENE["lights"]
        model.light_diffuse[:] = lights["diffuse"]
        model.light_ambient[:] = lights["ambient"]
        model.light_dir[:] = np.asarray(lights["dir"]) / np.linalg.norm(lights["dir"])

    def table_top(model, data, xy) -> float:
        """The height of the table top (the geoms of material ``table_wood``) above ``xy``."""
        material = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "table_wood")
        tops = []
        for g in np.flatnonzero(model.geom_matid == material):
            rotation = data.geom_xmat[g].reshape(3, 3)
            centre = data.geom_xpos[g] + rotation @ model.geom_aabb[g][:3]
            half = np.abs(rotation) @ model.geom_aabb[g][3:]
            if np.all(np.abs(np.asarray(xy) - centre[:2]) <= half[:2]):
                tops.append(centre[2] + half[2])
        if not tops:
            raise RuntimeError(f"scene='unseen': no table top under the distractor at {xy} in this Meta-World model")
        return float(max(tops))

    def draw_distractors(viewer, model, data) -> None:
        """Every render of ``viewer`` adds :data:`UNSEEN_SCENE`'s distractors, standing on the table.

        Gymnasium's viewer rebuilds its ``mjvScene`` from the model on each render, then adds the
        markers queued with ``add_marker`` and forgets them, so they are queued before each render.
        """
        markers = []
        for d in UNSEEN_SCENE["distractors"]:
            size = np.asarray(d["size"], float)
            pos = np.array([*d["xy"], table_top(model, data, d["xy"]) + size[2]])
            markers.append({"type": getattr(mujoco.mjtGeom, f"mjGEOM_{d['type'].upper()}"), "size": size, "pos": pos,
                            "rgba": np.asarray(d["rgba"], np.float32)})  # fmt: skip
        render = viewer.render

        def render_with_distractors(*args, **kwargs):
            for marker in markers:
                viewer.add_marker(**marker)
            return render(*args, **kwargs)

        viewer.render = render_with_distractors

    class ArvrmMetaworldGymEnv(lerobot_metaworld.MetaworldEnv):
        """LeRobot's Meta-World env rendering ``observation_height x observation_width`` frames.

        Args:
            task: single Meta-World task, e.g. ``reach-v3`` (``metaworld-`` prefix allowed).
            camera_name: Meta-World camera (``corner2`` as LeRobot).
            obs_type: ``pixels_agent_pos`` or ``pixels``.
            render_mode: ``rgb_array``.
            observation_width, observation_height: rendered image size (default 128x128).
            shadows: keep MuJoCo shadows (LeRobot's look, ~3-4x slower on CPU). Default off.
            multisamples: MuJoCo's multisample anti-aliasing (``vis.quality.offsamples``; 4 is
                MuJoCo's default and LeRobot's look). Default 0: half the CPU render time; only
                object edges change (mean |difference| 1.7 of 255 at 128 px).
            reflections: render reflective materials' reflections (LeRobot's look). Default off:
                a third less render time, and from the ``corner2`` camera the frames are the same
                pixels (no reflection is in view).
            reset_on_success: LeRobot resets the env inside ``step`` on success (default True).
            instruction_set: ``train`` (``paraphrases.training_instruction``: LeRobot's
                ``task_description`` unless two tasks share it) or ``paraphrase`` (a held-out
                paraphrase chosen from the reset seed).
            max_episode_steps: truncate episodes after this many steps (1..500; Meta-World: 500).
            scene: ``train`` (Meta-World's look) or ``unseen`` (:data:`UNSEEN_SCENE`: other
                table, colours, lights and four rendered-only distractors; the same physics).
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
            multisamples: int = 0,
            reflections: bool = False,
            reset_on_success: bool = True,
            instruction_set: str = "train",
            max_episode_steps: int = 500,
            scene: str = "train",
        ):
            if not 1 <= int(max_episode_steps) <= 500:
                raise ValueError(
                    f"max_episode_steps={max_episode_steps} (--env.episode_length of --env.type=arvrm_metaworld) "
                    "must be in 1..500: Meta-World itself ends every episode at 500 steps."
                )
            if instruction_set not in INSTRUCTION_SETS:
                raise ValueError(
                    f"instruction_set={instruction_set!r} is not one of {INSTRUCTION_SETS} "
                    "(--env.instruction_set of --env.type=arvrm_metaworld)."
                )
            if scene not in SCENES:
                raise ValueError(f"scene={scene!r} is not one of {SCENES} (--env.scene of --env.type=arvrm_metaworld).")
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
            if int(multisamples) < 0:
                raise ValueError(f"multisamples={multisamples} must be >= 0 (--env.multisamples of --env.type=arvrm_metaworld)")
            self.shadows = bool(shadows)
            self.multisamples = int(multisamples)
            self.reflections = bool(reflections)
            self.reset_on_success = bool(reset_on_success)
            self.last_raw_obs: np.ndarray | None = None
            self._in_step = False
            self.instruction_set = instruction_set
            self.scene = scene
            self._last_frame: np.ndarray | None = None
            self._max_episode_steps = int(max_episode_steps)
            self._elapsed_steps = 0
            # Replace LeRobot's text right away: a paraphrase run must never show a training
            # instruction, and LeRobot's text is not distinct for every task.
            if instruction_set == "paraphrase":
                self.task_description = paraphrases_of(self.task)[0]
            else:
                self.task_description = training_instruction(self.task)

        def _ensure_env(self) -> None:
            if self._env is not None:
                return
            # LeRobot's construction (MetaworldEnv._ensure_env: MT1 task, corner2 patch, seeded
            # resets), line for line, except that the MT1 benchmark comes from a per-process cache:
            # building it samples its 50 task variants, 0.6 s that each sub-env of an evaluation
            # batch paid again for the same seed-42 variants.
            mt1 = _mt1_benchmark(self._env_name)
            env = mt1.train_classes[self._env_name](render_mode="rgb_array", camera_name=self.camera_name)
            env.set_task(mt1.train_tasks[0])
            if self.camera_name == "corner2":
                env.model.cam_pos[2] = [0.75, 0.075, 0.7]
            env.reset()
            env._freeze_rand_vec = False  # otherwise no randomization
            env.seeded_rand_vec = True  # use seeded RNG so reset(seed=X) controls object positions
            w, h = int(self.observation_width), int(self.observation_height)
            model = env.model
            # Read by MjrContext when the offscreen viewer is created (below). The offscreen
            # framebuffer is the viewport's size: Meta-World's 640x480 would be cleared and
            # resolved at full size for every 128 px frame.
            model.vis.global_.offwidth, model.vis.global_.offheight = w, h
            model.vis.quality.offsamples = self.multisamples
            if not self.shadows:
                model.vis.quality.shadowsize = 0
                model.light_castshadow[:] = 0
            if self.scene == "unseen":
                apply_unseen_scene(model)
            renderer = env.mujoco_renderer
            if renderer._viewers:  # pragma: no cover - LeRobot's _ensure_env does not render
                raise RuntimeError("Meta-World env was rendered before its resolution could be set")
            renderer.width, renderer.height = w, h
            env.width, env.height = w, h
            viewer = renderer._get_viewer(env.render_mode)  # the mode the inner env renders in
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(self.reflections)
            if self.scene == "unseen":
                draw_distractors(viewer, model, env.data)
            # Last: an env whose set-up failed (a scene its model cannot take) fails again on the next call.
            self._env = env

        def _format_raw_obs(self, raw_obs):
            self.last_raw_obs = np.array(raw_obs, dtype=np.float64, copy=True)
            obs = super()._format_raw_obs(raw_obs)
            img = obs["pixels"]
            if img.shape != (self.observation_height, self.observation_width, 3):
                raise RuntimeError(
                    f"Meta-World rendered {img.shape}, expected "
                    f"{(self.observation_height, self.observation_width, 3)}"
                )
            self._last_frame = img
            return obs

        def render(self):
            # The observation's frame is this scene from the same camera at the same size (the
            # visualization size is the observation size): lerobot-eval's video callback calls
            # render() after every step, which would otherwise render each frame twice.
            if self._last_frame is None:
                return super().render()
            return self._last_frame.copy()

        def step(self, action):
            self._in_step = True
            self._elapsed_steps += 1
            try:
                obs, reward, terminated, truncated, info = super().step(action)
            finally:
                self._in_step = False
            return obs, reward, terminated, truncated or self._elapsed_steps >= self._max_episode_steps, info

        def reset(self, seed: int | None = None, **kwargs):
            if self._in_step and not self.reset_on_success:
                # LeRobot's step() calls self.reset() on success and ignores its return value.
                return None
            self._elapsed_steps = 0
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
