"""``--env.type=arvrm_metaworld``: LeRobot's Meta-World env at a configurable resolution, shadows off.

This is LeRobot 0.6.1's own Meta-World environment (``lerobot.envs.metaworld.MetaworldEnv``, the
``--env.type=metaworld`` choice) with two rendering changes:

* the camera image is rendered at ``observation_height x observation_width`` (default 128x128)
  instead of MuJoCo's 480x480, directly by MuJoCo (no resize, so no interpolation artefacts);
* shadows are switched off by default (``shadows=False``), which is ~3-4x faster on a CPU (Mesa
  llvmpipe) renderer, and so are multisample anti-aliasing (``multisamples=0``; MuJoCo's is 4) and
  reflections (``reflections=False``): together a third of the render time at 128 px.

one change of naming: the camera's feature is ``pixels``, the observation's own key, where LeRobot
says ``pixels/top`` (or ``top``). ``lerobot-eval --eval.recording=true`` names the recorded
dataset's features after these keys, which must not contain ``/``, and finds a camera's frames
under ``pixels``; with LeRobot's name it stops ("Feature names should not contain '/'").

Episodes end at a per-task step cap (``episode_length``, below) instead of always at Meta-World's
500 steps, and each sub-env of a batch stops simulating once its episode has ended (LeRobot's
``FreezeAfterEpisodeEnd``; ``lerobot-eval`` keeps stepping finished sub-envs until the whole batch is
done and ignores those steps), so ``--eval.batch_size=N`` costs what its episodes need.

And two evaluation options, off by default: ``instruction_set=paraphrase`` replaces each task's
instruction (``task_description``) by held-out paraphrases (``lerobot_arvrm.envs.paraphrases``) for
the "unseen instruction" evaluation, and ``scene=unseen`` renders a look training never saw
(``metaworld_sim.UNSEEN_SCENE``) for the "unseen scene" evaluation.

Everything else is inherited unchanged from LeRobot: the ``corner2`` camera and its position patch,
the 180-degree image flip, observation keys (``pixels`` HWC uint8 and ``agent_pos`` (4,) float64,
mapped by ``features_map`` to ``observation.image`` / ``observation.state``), the
``task_description`` text (``lerobot.envs.metaworld.TASK_DESCRIPTIONS``, except for the one task
whose text LeRobot shares with another, ``paraphrases.TRAINING_OVERRIDES``, and unless
``instruction_set=paraphrase``), ``info["is_success"]``,
termination on success, seeded object positions
(``reset(seed=...)``), the ``Box(-1, 1, (4,), float32)`` action space and the vector-env layout
``{task_group: {task_id: VectorEnv}}``.

Task strings are the ones ``--env.type=metaworld`` accepts (a task like ``reach-v3``, optionally
``metaworld-reach-v3``, a difficulty group ``easy``/``medium``/``hard``/``very_hard``, or a comma
separated list of those), plus ``mt10`` and ``mt50`` (Meta-World's benchmark task lists). Unknown
names raise a ``ValueError`` listing the valid ones (LeRobot itself fails later with a bare
``KeyError``).

This module must stay importable without Meta-World (the plugin imports it on every LeRobot CLI
start): ``metaworld`` and ``lerobot.envs.metaworld`` are only imported inside functions, when envs
are created or task names are resolved.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig, MetaworldEnv, _make_vec_env_cls
from lerobot.utils.constants import OBS_IMAGE

from .metaworld_sim import SCENES
from .paraphrases import INSTRUCTION_SETS

__all__ = [
    "ArvrmMetaworldEnvConfig",
    "expand_metaworld_tasks",
    "metaworld_task_names",
    "metaworld_task_groups",
]

#: Benchmark task lists accepted in addition to LeRobot's difficulty groups.
_BENCHMARK_GROUPS = ("mt10", "mt50")


def _strip_prefix(name: str) -> str:
    # LeRobot's MetaworldEnv accepts (and strips) a "metaworld-" prefix.
    return name.removeprefix("metaworld-")


def metaworld_task_names() -> list[str]:
    """All single Meta-World v3 task names LeRobot knows (keys of its ``TASK_DESCRIPTIONS``)."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    return list(TASK_DESCRIPTIONS)


def metaworld_task_groups() -> dict[str, list[str]]:
    """Task-group name -> task list: LeRobot's difficulty groups plus ``mt10`` and ``mt50``."""
    import metaworld.env_dict as mw_env_dict
    from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS

    groups = {name: list(tasks) for name, tasks in DIFFICULTY_TO_TASKS.items()}
    groups["mt10"] = list(mw_env_dict.MT10_V3)
    groups["mt50"] = list(mw_env_dict.MT50_V3)
    return groups


def expand_metaworld_tasks(task: str) -> dict[str, list[str]]:
    """Resolve a task string the way LeRobot's ``create_metaworld_envs`` does, but strictly.

    ``task`` is a comma-separated list of entries; each entry is a group (``easy``, ``medium``,
    ``hard``, ``very_hard``, ``mt10``, ``mt50``) or a single task (``reach-v3`` or
    ``metaworld-reach-v3``). Returns ``{entry: [task, ...]}`` in input order; a single task maps to
    itself (prefix stripped), exactly like LeRobot's ``DIFFICULTY_TO_TASKS.get(group, [group])``.

    Raises:
        ValueError: for an empty string or any unknown name; the message lists the valid names.
    """
    entries = [t.strip() for t in str(task).split(",") if t.strip()]
    if not entries:
        raise ValueError("Meta-World task string is empty; give a task (e.g. reach-v3) or a group.")
    names = metaworld_task_names()
    known = set(names)
    groups = metaworld_task_groups()
    out: dict[str, list[str]] = {}
    unknown = []
    for entry in entries:
        if entry in groups:
            out[entry] = list(groups[entry])
        elif _strip_prefix(entry) in known:
            out[_strip_prefix(entry)] = [_strip_prefix(entry)]
        else:
            unknown.append(entry)
    if unknown:
        raise ValueError(
            f"Unknown Meta-World task name(s): {', '.join(map(repr, unknown))}. "
            f"Valid groups: {', '.join(groups)}. Valid tasks: {', '.join(sorted(names))}."
        )
    return out


@EnvConfig.register_subclass("arvrm_metaworld")
@dataclass
class ArvrmMetaworldEnvConfig(MetaworldEnv):
    """LeRobot's ``metaworld`` env config with a configurable render resolution and shadows off.

    Fields (all settable from the CLI as ``--env.<field>=...``):

    * ``task``: Meta-World task string: ``reach-v3`` (``metaworld-`` prefix allowed), a difficulty
      group ``easy``/``medium``/``hard``/``very_hard``, ``mt10``, ``mt50``, or a comma list of these.
    * ``fps``: 80, LeRobot's Meta-World fps (also the fps used for eval videos and datasets).
    * ``episode_length``: the step cap of every episode (1..500), or ``None`` (default) for each
      task's own cap: twice the 95th percentile of its scripted expert's successful episode
      lengths (``episode_caps``). An episode that reaches its cap is truncated, and
      ``_max_episode_steps`` (which ``lerobot-eval``'s rollout reads as its step limit) is the cap.
      LeRobot's ``metaworld`` env ignores this field (always 500 steps); ``500`` here gives the same.
    * ``obs_type``: ``pixels_agent_pos`` (image + 4-d state, the default) or ``pixels``.
    * ``render_mode``: ``rgb_array`` (the only mode).
    * ``multitask_eval``: kept from LeRobot's config (unused there as well).
    * ``observation_height`` / ``observation_width``: camera image size in pixels (default 128x128;
      480x480 gives LeRobot's resolution). MuJoCo renders at this size directly.
    * ``camera_name``: Meta-World camera, ``corner2`` as in LeRobot (its position patch and the
      image flip only apply to ``corner2``, as in LeRobot).
    * ``shadows``: render shadows (LeRobot: on). Off by default: ~3-4x faster CPU rendering.
    * ``multisamples``: MuJoCo's multisample anti-aliasing (LeRobot: 4). 0 by default: half the
      render time; object edges change a little (mean |difference| 1.7 of 255 at 128 px). Evaluate
      a policy on its training data's look: ``arvrm-collect-metaworld`` prints these flags for its
      dataset (``envs.metaworld_collect.rendered_look``).
    * ``reflections``: render reflections (LeRobot: on). Off by default: a third less render time;
      from ``corner2`` the frames are the same pixels (no reflective surface is in view).
    * ``instruction_set``: ``train`` (default) gives ``paraphrases.training_instruction``, the text
      of the collected training data (LeRobot's ``task_description``, with push-back-v3 told apart
      from push-v3). ``paraphrase`` gives a held-out paraphrase instead, chosen from each
      episode's reset seed (``lerobot_arvrm.envs.paraphrases.paraphrase_for_seed``): the "unseen
      instruction" evaluation.
    * ``scene``: ``train`` (default) renders Meta-World's look, the training data's. ``unseen``
      renders a look training never saw (``metaworld_sim.UNSEEN_SCENE``: another table top, floor
      and rim colours, lights, and four distractor objects that are drawn but not simulated), with
      the same physics, reward and success check: the "unseen scene" evaluation.
    * ``features`` / ``features_map``: derived in ``__post_init__`` like LeRobot's (``pixels`` ->
      ``observation.image``, ``agent_pos`` -> ``observation.state``, ``action`` (4,)), with the
      configured image shape and the camera under ``pixels`` instead of ``pixels/top`` / ``top``.
    """

    task: str = "reach-v3"
    fps: int = 80
    episode_length: int | None = None
    obs_type: str = "pixels_agent_pos"
    render_mode: str = "rgb_array"
    multitask_eval: bool = True
    observation_height: int = 128
    observation_width: int = 128
    camera_name: str = "corner2"
    shadows: bool = False
    multisamples: int = 0
    reflections: bool = False
    instruction_set: str = "train"
    scene: str = "train"

    def __post_init__(self):
        if self.instruction_set not in INSTRUCTION_SETS:
            raise ValueError(
                f"--env.instruction_set={self.instruction_set!r} is not valid; use one of "
                f"{', '.join(INSTRUCTION_SETS)} (train: LeRobot's instructions, paraphrase: held-out ones)."
            )
        if self.scene not in SCENES:
            raise ValueError(
                f"--env.scene={self.scene!r} is not valid; use one of {', '.join(SCENES)} (train: Meta-World's look, "
                "unseen: another table, colours, lights and distractors, the same physics)."
            )
        if self.episode_length is not None and not 1 <= self.episode_length <= 500:
            raise ValueError(
                f"--env.episode_length={self.episode_length} must be in 1..500 (Meta-World ends every episode at "
                "500 steps), or null for each task's expert-derived cap."
            )
        if self.observation_height <= 0 or self.observation_width <= 0:
            raise ValueError(
                f"observation_height/width must be positive, got "
                f"{self.observation_height}x{self.observation_width}"
            )
        super().__post_init__()  # LeRobot's keys (and its obs_type check), 480x480 under "pixels/top"/"top" ...
        for key in ("top", "pixels/top"):  # ... which become the configured shape under "pixels"
            self.features.pop(key, None)
        shape = (self.observation_height, self.observation_width, 3)
        self.features["pixels"] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)
        self.features_map = {**self.features_map, "pixels": OBS_IMAGE}

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {
            "obs_type": self.obs_type,
            "render_mode": self.render_mode,
            "camera_name": self.camera_name,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "shadows": self.shadows,
            "multisamples": self.multisamples,
            "reflections": self.reflections,
            "instruction_set": self.instruction_set,
            "scene": self.scene,
        }

    def episode_cap(self, task: str) -> int:
        """The step cap of ``task``'s episodes: ``episode_length``, else the task's expert-derived cap."""
        from .episode_caps import default_episode_cap

        return self.episode_length if self.episode_length is not None else default_episode_cap(task)

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        """``{task_group: {task_id: VectorEnv}}`` of ``n_envs`` envs per task, as LeRobot's.

        This mirrors ``lerobot.envs.metaworld.create_metaworld_envs`` (same grouping, task ids,
        Sync/lazy-Async vector envs), which cannot be called directly because it hard-codes its env
        class in the env factories. Each sub-env has its task's episode cap and is wrapped in
        LeRobot's ``FreezeAfterEpisodeEnd``.
        """
        import gymnasium as gym
        from lerobot.envs.utils import _LazyAsyncVectorEnv, freeze_after_episode_end

        from .metaworld_sim import ArvrmMetaworldGymEnv

        if self.task is None:
            raise ValueError("MetaWorld requires a task to be specified")
        if not isinstance(n_envs, int) or n_envs <= 0:
            raise ValueError(f"n_envs must be a positive int; got {n_envs}.")
        groups = expand_metaworld_tasks(self.task)
        env_cls = _make_vec_env_cls(use_async_envs, n_envs)
        is_async = env_cls is gym.vector.AsyncVectorEnv
        gym_kwargs = dict(self.gym_kwargs)
        print(
            f"Creating Meta-World envs | task_groups={list(groups)} | n_envs(per task)={n_envs} | "
            f"{self.observation_height}x{self.observation_width} shadows={self.shadows} "
            f"multisamples={self.multisamples} reflections={self.reflections} "
            f"instructions={self.instruction_set} scene={self.scene}"
        )
        out: dict[str, dict[int, Any]] = {}
        cached = None
        for group, tasks in groups.items():
            out[group] = {}
            for tid, task_name in enumerate(tasks):
                cap = self.episode_cap(task_name)
                fns = [
                    freeze_after_episode_end(
                        lambda tn=task_name, cap=cap: ArvrmMetaworldGymEnv(task=tn, max_episode_steps=cap, **gym_kwargs)
                    )
                    for _ in range(n_envs)
                ]
                if is_async:
                    lazy = _LazyAsyncVectorEnv(fns, *(cached or (None, None, None)))
                    cached = cached or (lazy.observation_space, lazy.action_space, lazy.metadata)
                    out[group][tid] = lazy
                else:
                    out[group][tid] = env_cls(fns)
        return out
