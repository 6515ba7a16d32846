"""``arvrm-collect-metaworld``: a LeRobotDataset v3 of Meta-World scripted-expert demonstrations.

The episodes are rolled out in ``ArvrmMetaworldGymEnv`` (the env of ``--env.type=arvrm_metaworld``,
i.e. LeRobot's Meta-World env rendered at ``--resolution``, shadows off), so every frame is exactly
what ``lerobot-eval`` feeds a policy from that env, before LeRobot's ``preprocess_observation``:

===================== ========================== ==============================================
dataset key           dtype / shape              content
===================== ========================== ==============================================
``observation.image`` image or video (R, R, 3)   ``obs["pixels"]`` (corner2 camera, flipped as
                                                 LeRobot does), uint8 HWC
``observation.state`` float32 (4,)               ``obs["agent_pos"]`` (hand xyz, gripper)
``action``            float32 (4,)               action executed at this frame: expert action
                                                 + N(0, ``--action-noise``), clipped to [-1, 1]
``next.reward``       float32 (1,)               Meta-World reward after the action
``next.success``      bool (1,)                  ``info["is_success"]`` after the action
``next.done``         bool (1,)                  True on the last frame of the episode
task                  string                     the env's ``task_description``
                                                 (``paraphrases.training_instruction``)
===================== ========================== ==============================================

(the ``next.*`` keys follow LeRobot's ``lerobot-eval --eval.recording`` format; policies ignore
them.) fps is 80 (LeRobot's Meta-World fps) and ``robot_type`` is ``sawyer``.

Episodes, success and seeds
---------------------------
* Attempt ``a`` (0, 1, 2, ...) of task ``t`` resets the env with ``seed + a`` (this fixes the
  object and goal positions, LeRobot's seeded reset) and, when ``--action-noise > 0``, draws the
  noise from ``numpy.random.default_rng([seed + a, TASK_NAME_TO_ID[t]])``.
* The expert is ``lerobot.envs.metaworld.TASK_POLICY_MAPPING[t]`` (``metaworld.policies``), fed the
  full 39-d Meta-World state.
* An attempt succeeds if ``info["is_success"]`` is true at some step (LeRobot's eval counts an
  episode as a success the same way: its env terminates at the first success). A successful
  attempt is recorded up to and including ``--post-success-steps`` (default 10) steps after the
  first successful step, i.e. ``first_success_step + 1 + post_success_steps`` frames, capped at
  the 500-step limit. Failed attempts (no success in 500 steps) are discarded.
* Attempts run in order until ``--episodes-per-task`` successes or
  ``ceil(max_attempts_factor * episodes_per_task)`` attempts. Dataset episode ``e`` of task ``t`` is
  the ``e``-th successful attempt; its attempt index and seed are listed in
  ``meta/arvrm_collect.json`` (with the per-task success rates). With experts that always succeed,
  episode ``e`` uses seed ``seed + e``.
* Keep ``[seed, seed + max_attempts)`` away from the seeds ``lerobot-eval`` uses (``--seed``,
  default 1000, then 1000 + episode) if you evaluate on the same tasks.

Resumability
------------
The collector is a :class:`lerobot_arvrm.job.ResumableJob`, as the other dataset tools. Everything
happens in a work directory next to the output, ``<root>/../.<root name>.collect-work``, under the
output's one lock (``<root>/../.<root name>.lock``, whichever tool writes that output):

1. ``config.json`` holds the fingerprint of every argument that affects the output. A rerun with
   the same arguments resumes; different arguments are refused (or, with ``--overwrite``, the
   work directory is discarded).
2. Each successful attempt is written to ``episodes/<task>/attempt_<a>.npz`` (temp file, fsync,
   atomic rename) and then committed by one fsynced line in ``journal.jsonl`` (failed attempts get a
   line too). A kill loses at most the attempt in flight; a torn last journal line is dropped on
   resume. Resuming replays the journal in attempt order and continues with the first attempt that
   is not journaled, so the result is identical to an uninterrupted run.
3. When all tasks are done the dataset is built from the journal into ``<work>/dataset``
   (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``), and renamed to
   ``<root>`` in one ``rename``. A kill during the build just rebuilds on the next run. The work
   directory is then deleted.

So ``<root>`` either does not exist or is a complete, finalized dataset.

Evaluating on the frames it trained on
--------------------------------------
A policy sees frames rendered with the collection's settings (resolution, camera, shadows,
anti-aliasing, reflections); evaluated on frames rendered otherwise it acts on images it never saw
(anti-aliasing alone cost a checkpoint 2 of 10 episodes, ``docs/evaluation.md``).
:func:`rendered_look` reads those settings back from ``meta/arvrm_collect.json`` as
``arvrm_metaworld`` env fields; the collection's summary prints them as ``lerobot-eval`` flags, and
``pipeline.evaluate`` passes them itself. Rerunning a finished
collection with the same arguments only reports it. An existing ``<root>`` made with other
arguments is an error (``--overwrite`` replaces it, but only once the new dataset is complete);
a ``<root>`` the collector did not make is never replaced, even with ``--overwrite``.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..job import JobConfig, JobError, ResumableJob
from ..resumable import Journal, atomic_write_npz

FORMAT_VERSION = 2  # 2: every attempt in a fresh env (attempts no longer depend on the one before)
FPS = 80  # LeRobot's Meta-World fps (lerobot.envs.configs.MetaworldEnv.fps)
ROBOT_TYPE = "sawyer"
MAX_EPISODE_STEPS = 500  # Meta-World's max_path_length, LeRobot's _max_episode_steps
CAMERA_NAME = "corner2"
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "gripper"]
INFO_FILE = "arvrm_collect.json"  # written to <root>/meta/

__all__ = [
    "CollectConfig",
    "CollectJob",
    "CollectResult",
    "TaskStats",
    "collect",
    "dataset_features",
    "env_flags",
    "main",
    "rendered_look",
]


class CollectError(JobError):
    """A user-facing error (bad arguments, conflicting output directory)."""


@dataclass
class CollectConfig(JobConfig):
    """Arguments of :func:`collect` (the CLI flags, with ``-`` or ``_``; ``-n`` is
    ``--episodes-per-task``, ``--task`` is ``--tasks``)."""

    tasks: str = "reach-v3"
    """One task (``reach-v3``), a comma list, ``mt10``, ``mt50`` or easy/medium/hard/very_hard."""
    episodes_per_task: int = 10
    """Successful episodes to keep per task."""
    seed: int = 0
    """Base seed: attempt ``a`` of every task resets with ``seed + a``."""
    resolution: int = 128
    """Square image size (pixels)."""
    action_noise: float = 0.0
    """Std of gaussian noise added to the expert action (before clipping to [-1, 1])."""
    root: str | Path | None = None
    """Output directory; default ``$HF_LEROBOT_HOME/<repo_id>`` as for LeRobotDataset."""
    repo_id: str = "local/metaworld"
    max_attempts_factor: float = 3.0
    """At most ``ceil(factor * episodes_per_task)`` attempts per task."""
    video: bool = True
    """Store ``observation.image`` as MP4 video (True) or as PNG images in the parquet (False)."""
    post_success_steps: int = 10
    """Steps recorded after the first successful step."""
    shadows: bool = False
    """Render shadows (LeRobot's look; ~3x slower on CPU)."""
    multisamples: int = 0
    """MuJoCo's multisample anti-aliasing (LeRobot's look: 4); 0 halves the render time."""
    reflections: bool = False
    """Render reflections (LeRobot's look); from ``corner2`` the frames are the same pixels."""


@dataclass
class TaskStats:
    task: str
    description: str
    attempts: int = 0
    successes: int = 0
    episodes: int = 0
    frames: int = 0
    seeds: list[int] = field(default_factory=list)  # seeds of the kept episodes, in order

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else float("nan")

    def count(self, success: bool, frames: int, seed: int) -> None:
        """One attempt; a successful one is a kept episode of ``frames`` frames from ``seed``."""
        self.attempts += 1
        if success:
            self.successes += 1
            self.episodes += 1
            self.frames += frames
            self.seeds.append(seed)


@dataclass
class CollectResult:
    root: Path
    repo_id: str
    tasks: dict[str, TaskStats]
    num_episodes: int
    num_frames: int
    rollout_s: float = 0.0  # simulation + staging time of this run (0 for journaled attempts)
    build_s: float = 0.0  # dataset writing time of this run
    attempts_run: int = 0  # attempts simulated by this run
    attempts_resumed: int = 0  # attempts taken from the journal of an interrupted run
    already_complete: bool = False

    @classmethod
    def from_info(cls, root: Path, repo_id: str, info: dict, already_complete: bool) -> CollectResult:
        """The result a collection's info file (its ``"tasks"``: ``TaskStats`` fields) records."""
        tasks = {t: TaskStats(**{k: v for k, v in d.items() if k != "success_rate"}) for t, d in info["tasks"].items()}
        return cls(root=root, repo_id=repo_id, tasks=tasks, num_episodes=sum(s.episodes for s in tasks.values()),
                   num_frames=sum(s.frames for s in tasks.values()), already_complete=already_complete)  # fmt: skip


def dataset_features(resolution: int, video: bool) -> dict[str, dict]:
    """The ``LeRobotDataset.create`` features of the collected dataset."""
    return {
        "observation.image": {
            "dtype": "video" if video else "image",
            "shape": (resolution, resolution, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (4,), "names": list(ACTION_NAMES)},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }


# ---------------------------------------------------------------------------------------------
# helpers


def resolve_tasks(tasks: str) -> list[str]:
    """Flat, de-duplicated task list of a task string (see ``expand_metaworld_tasks``)."""
    from .metaworld_env import expand_metaworld_tasks

    try:
        groups = expand_metaworld_tasks(tasks)
    except ValueError as e:
        raise CollectError(str(e)) from None
    out: list[str] = []
    for group_tasks in groups.values():
        for t in group_tasks:
            if t not in out:
                out.append(t)
    return out


def _settings(cfg: CollectConfig, tasks: list[str]) -> dict[str, Any]:
    return {
        "repo_id": cfg.repo_id,
        "tasks": tasks,
        "episodes_per_task": int(cfg.episodes_per_task),
        "seed": int(cfg.seed),
        "resolution": int(cfg.resolution),
        "action_noise": float(cfg.action_noise),
        "max_attempts_factor": float(cfg.max_attempts_factor),
        "post_success_steps": int(cfg.post_success_steps),
        "shadows": bool(cfg.shadows),
        "multisamples": int(cfg.multisamples),
        "reflections": bool(cfg.reflections),
        "video": bool(cfg.video),
        "camera": CAMERA_NAME,
        "fps": FPS,
    }


# What the collector rendered with before these settings were recorded (the fields came in with
# the faster defaults): MuJoCo's anti-aliasing and reflections.
_UNRECORDED_LOOK = {"multisamples": 4, "reflections": True}


def rendered_look(root: str | Path) -> dict[str, Any] | None:
    """The ``arvrm_metaworld`` env fields that render frames as the dataset at ``root`` was rendered.

    Returns ``{"observation_height", "observation_width", "camera_name", "shadows", "multisamples",
    "reflections"}`` from ``<root>/meta/arvrm_collect.json`` (its fingerprint; for a copy edited by
    LeRobot's tools and given its sidecars by ``arvrm-carry-sidecars``, the fingerprint it was
    edited from), or ``None`` when the dataset has no such file (not made by this collector).
    """
    path = Path(root) / "meta" / INFO_FILE
    if not path.is_file():
        return None
    info = json.loads(path.read_text())
    # An edited copy's edits are {"root", "fingerprint"} steps, oldest first: the first holds the
    # collection's fingerprint (edits change which frames there are, not how they look).
    made = info.get("fingerprint") or ((info.get("edited_from") or [{}])[0]).get("fingerprint")
    if not isinstance(made, dict) or "resolution" not in made:
        raise ValueError(
            f"{path}: no collection settings under 'fingerprint' or 'edited_from'; "
            "is it a file of arvrm-collect-metaworld (or of arvrm-carry-sidecars)?"
        )
    made = {**_UNRECORDED_LOOK, **made}
    return {
        "observation_height": int(made["resolution"]),
        "observation_width": int(made["resolution"]),
        "camera_name": str(made["camera"]),
        "shadows": bool(made["shadows"]),
        "multisamples": int(made["multisamples"]),
        "reflections": bool(made["reflections"]),
    }


def env_flags(look: dict[str, Any]) -> list[str]:
    """``rendered_look``'s fields as ``lerobot-eval`` flags of ``--env.type=arvrm_metaworld``."""
    return [f"--env.{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in look.items()]


_EP_KEYS = ("image", "state", "action", "reward", "success")


def _load_episode_npz(path: Path, n_frames: int | None = None) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        ep = {k: z[k] for k in _EP_KEYS}
    if n_frames is not None and any(len(v) != n_frames for v in ep.values()):
        raise ValueError(f"{path}: expected {n_frames} frames")
    return ep


def _rollout(env, expert, seed: int, noise_rng, action_noise: float, post_success_steps: int):
    """One attempt. Returns (success, first_success_step, episode arrays or None)."""
    with warnings.catch_warnings():
        # metaworld.policies warns on every step whose action exceeds [-1, 1] (we clip, as the env)
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
        return _rollout_inner(env, expert, seed, noise_rng, action_noise, post_success_steps)


def _rollout_inner(env, expert, seed, noise_rng, action_noise, post_success_steps):
    obs, _ = env.reset(seed=seed)
    images, states, actions, rewards, successes = [], [], [], [], []
    first_success = None
    for t in range(MAX_EPISODE_STEPS):
        action = np.asarray(expert.get_action(env.last_raw_obs), dtype=np.float64)
        if action_noise > 0:
            action = action + noise_rng.normal(0.0, action_noise, size=action.shape)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        images.append(obs["pixels"])
        states.append(np.asarray(obs["agent_pos"], dtype=np.float32))
        actions.append(action)
        obs, reward, _terminated, _truncated, info = env.step(action)
        success = bool(info["is_success"])
        rewards.append(np.float32(reward))
        successes.append(success)
        if success and first_success is None:
            first_success = t
        if first_success is not None and t - first_success >= post_success_steps:
            break
    if first_success is None:
        return False, None, None
    ep = {
        "image": np.stack(images).astype(np.uint8),
        "state": np.stack(states).astype(np.float32),
        "action": np.stack(actions).astype(np.float32),
        "reward": np.asarray(rewards, dtype=np.float32),
        "success": np.asarray(successes, dtype=bool),
    }
    return True, first_success, ep


# ---------------------------------------------------------------------------------------------
# main entry point


class CollectJob(ResumableJob[CollectResult]):
    """``arvrm-collect-metaworld`` as a :class:`~lerobot_arvrm.job.ResumableJob`: units are
    attempts."""

    tool = "arvrm-collect-metaworld"
    what = "collection"
    error = CollectError
    config_class = CollectConfig
    info_path = f"meta/{INFO_FILE}"
    work_suffix = "collect-work"
    format_version = FORMAT_VERSION
    flag_aliases = {"n": "episodes_per_task", "task": "tasks"}

    @classmethod
    def setup_process(cls) -> None:
        super().setup_process()
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (osmesa works too)

    @classmethod
    def extra_commands(cls) -> dict[str, Callable[[], None]]:
        return {"--list-tasks": _print_tasks}

    def prepare(self) -> Path:
        from lerobot.utils.constants import HF_LEROBOT_HOME

        cfg = self.cfg
        for ok, message in (
            (cfg.episodes_per_task >= 1, "--episodes-per-task must be >= 1"),
            (cfg.resolution >= 8, "--resolution must be >= 8"),
            (cfg.seed >= 0, "--seed must be >= 0"),
            (cfg.action_noise >= 0, "--action-noise must be >= 0"),
            (cfg.post_success_steps >= 0, "--post-success-steps must be >= 0"),
            (cfg.max_attempts_factor >= 1, "--max-attempts-factor must be >= 1"),
        ):
            if not ok:
                raise CollectError(message)
        self.tasks = resolve_tasks(cfg.tasks)
        self.max_attempts = math.ceil(cfg.max_attempts_factor * cfg.episodes_per_task)
        root = Path(cfg.root) if cfg.root is not None else Path(HF_LEROBOT_HOME) / cfg.repo_id
        self.root = root.expanduser().absolute()
        return self.root

    def settings(self) -> dict:
        return _settings(self.cfg, self.tasks)

    def packages(self) -> tuple[str, ...]:
        return ("lerobot", "metaworld", "mujoco")

    def unit_key(self, entry: dict) -> tuple[str, int]:
        """Journal key of an attempt; raises on entries missing the fields the collector reads."""
        bool(entry["success"]), int(entry["seed"]), int(entry["n_frames"])
        return str(entry["task"]), int(entry["attempt"])

    def execute(self, work: Path, journal: Journal) -> tuple[Path, dict, CollectResult]:
        from .paraphrases import training_instruction

        cfg, tasks, max_attempts = self.cfg, self.tasks, self.max_attempts
        stats = {t: TaskStats(task=t, description=training_instruction(t)) for t in tasks}
        kept: dict[str, list[dict]] = {t: [] for t in tasks}
        n = cfg.episodes_per_task
        self.attempts_run = self.attempts_resumed = 0
        t0 = time.perf_counter()

        if cfg.seed <= 1000 < cfg.seed + max_attempts:
            print(
                f"note: attempt seeds [{cfg.seed}, {cfg.seed + max_attempts}) include 1000, "
                "lerobot-eval's default first seed; use another --seed if you evaluate on these "
                "tasks."
            )

        bar = self.bar(total=len(tasks) * n, desc="episodes", unit="ep")
        try:
            for task in tasks:
                self._collect_task(task, stats[task], kept[task], journal, work, bar)
                st = stats[task]
                if st.episodes < n:
                    bar.update(n - st.episodes)
                    print(
                        f"warning: {task}: only {st.episodes}/{n} successful episodes in "
                        f"{max_attempts} attempts (raise --max-attempts-factor)."
                    )
        finally:
            bar.close()
        rollout_s = time.perf_counter() - t0

        total = sum(s.episodes for s in stats.values())
        if total == 0:
            raise CollectError("No successful episode was collected; nothing to write.")

        # ---- build the dataset from the journal (the base publishes it with one rename)
        t1 = time.perf_counter()
        with self.dataset_build(work) as build:
            self._build_dataset(kept, stats, work, build)
        info = {
            "tasks": {t: stats_json(s) for t, s in stats.items()},
            "episodes": [
                {
                    "episode_index": i,
                    "task": e["task"],
                    "attempt": e["attempt"],
                    "seed": e["seed"],
                    "first_success_step": e["first_success_step"],
                    "length": e["n_frames"],
                }
                for i, e in enumerate(e for t in tasks for e in kept[t])
            ],
        }
        res = self.result_from_info(info, already_complete=False)
        res.rollout_s, res.build_s = rollout_s, time.perf_counter() - t1
        res.attempts_run, res.attempts_resumed = self.attempts_run, self.attempts_resumed
        return build, info, res

    def _collect_task(self, task, st: TaskStats, kept: list, journal: Journal, work: Path, bar):
        """Attempts of one task until enough successes: journaled ones replayed, others run."""
        from lerobot.envs.metaworld import TASK_NAME_TO_ID, TASK_POLICY_MAPPING

        from .metaworld_sim import make_gym_env

        cfg = self.cfg
        for attempt in range(self.max_attempts):
            if st.episodes >= cfg.episodes_per_task:
                break
            seed = cfg.seed + attempt
            entry = journal.entries.get((task, attempt))
            ep_path = _episode_path(work, task, attempt)
            if entry is not None and entry["success"]:
                try:  # a journaled success must have its (atomically written) file
                    _load_episode_npz(ep_path, entry["n_frames"])
                except Exception:  # noqa: BLE001 - lost/corrupt file: redo this attempt
                    journal.drop((task, attempt))
                    entry = None
            if entry is None:
                # A fresh env per attempt: a Meta-World env carries physics state across
                # resets, so an attempt run after another differed from the same attempt
                # run first, as a resumed collection runs it.
                env = make_gym_env(
                    task,
                    camera_name=CAMERA_NAME,
                    obs_type="pixels_agent_pos",
                    observation_width=cfg.resolution,
                    observation_height=cfg.resolution,
                    shadows=cfg.shadows,
                    multisamples=cfg.multisamples,
                    reflections=cfg.reflections,
                    reset_on_success=False,
                )
                noise_rng = np.random.default_rng([seed, TASK_NAME_TO_ID[task]])
                try:
                    success, first, ep = _rollout(
                        env, TASK_POLICY_MAPPING[task](), seed, noise_rng, cfg.action_noise,
                        cfg.post_success_steps,
                    )
                finally:
                    env.close()
                if success:
                    atomic_write_npz(ep_path, ep)
                entry = {
                    "task": task,
                    "attempt": attempt,
                    "seed": seed,
                    "success": success,
                    "first_success_step": first,
                    "n_frames": 0 if ep is None else len(ep["action"]),
                }
                journal.append(entry)
                self.attempts_run += 1
            else:
                self.attempts_resumed += 1
            st.count(entry["success"], entry["n_frames"], entry["seed"])
            if entry["success"]:
                kept.append(entry)
                bar.update(1)
            bar.set_postfix(task=task, attempt=attempt, ok=f"{st.successes}/{st.attempts}")
            self.event("attempt", entry)

    def _build_dataset(self, kept, stats, work, build) -> None:
        cfg = self.cfg
        ds = self.create_dataset(
            build,
            video=cfg.video,
            longest_episode=max(e["n_frames"] for entries in kept.values() for e in entries),
            repo_id=cfg.repo_id,
            fps=FPS,
            features=dataset_features(cfg.resolution, cfg.video),
            robot_type=ROBOT_TYPE,
        )
        bar = self.bar(total=sum(len(v) for v in kept.values()), desc="writing", unit="ep")
        try:
            index = 0
            for task in self.tasks:
                desc = stats[task].description
                for entry in kept[task]:
                    path = _episode_path(work, task, entry["attempt"])
                    ep = _load_episode_npz(path, entry["n_frames"])
                    n_frames = len(ep["action"])
                    for i in range(n_frames):
                        ds.add_frame(
                            {
                                "observation.image": ep["image"][i],
                                "observation.state": ep["state"][i],
                                "action": ep["action"][i],
                                "next.reward": ep["reward"][i : i + 1],
                                "next.success": ep["success"][i : i + 1],
                                "next.done": np.array([i == n_frames - 1]),
                                "task": desc,
                            }
                        )
                    ds.save_episode()
                    bar.update(1)
                    self.event(
                        "build_episode", {"index": index, "task": task, "attempt": entry["attempt"]}
                    )
                    index += 1
        finally:
            bar.close()
        ds.finalize()

    def result_from_info(self, info: dict, already_complete: bool = True) -> CollectResult:
        return CollectResult.from_info(self.root, self.cfg.repo_id, info, already_complete)

    def print_summary(self, res: CollectResult, elapsed: float) -> None:
        print(f"\nMeta-World expert collection -> {res.root} (repo_id {res.repo_id})")
        print(f"{'task':32s} {'success':>9s} {'rate':>6s} {'episodes':>8s} {'frames':>7s}")
        for s in res.tasks.values():
            print(
                f"{s.task:32s} {s.successes:4d}/{s.attempts:<4d} {100 * s.success_rate:5.1f}% "
                f"{s.episodes:8d} {s.frames:7d}"
            )
        att = sum(s.attempts for s in res.tasks.values())
        suc = sum(s.successes for s in res.tasks.values())
        if att:
            print(
                f"{'all':32s} {suc:4d}/{att:<4d} {100 * suc / att:5.1f}% {res.num_episodes:8d} "
                f"{res.num_frames:7d}"
            )
        look = rendered_look(res.root)
        print(
            "evaluate a policy trained on it on frames rendered as these: lerobot-eval --env.type=arvrm_metaworld "
            + " ".join(env_flags(look))
        )
        if not res.already_complete:
            print(
                f"attempts simulated: {res.attempts_run} (+{res.attempts_resumed} from the "
                f"journal); rollouts {res.rollout_s:.1f} s, dataset writing {res.build_s:.1f} s, "
                f"total {elapsed:.1f} s"
            )


def _episode_path(work: Path, task: str, attempt: int) -> Path:
    return work / "episodes" / task / f"attempt_{attempt:05d}.npz"


def collect(
    cfg: CollectConfig,
    *,
    on_event: Callable[[str, dict], None] | None = None,
) -> CollectResult:
    """Collect (or resume collecting) the dataset described by ``cfg``; returns per-task stats.

    ``on_event(kind, info)`` is called after each journaled attempt (``kind="attempt"``, info with
    task/attempt/seed/success/n_frames) and after each episode written during the build
    (``kind="build_episode"``, info with index/task/attempt). Exceptions it raises propagate
    (the tests use this to simulate a kill).
    """
    return CollectJob(cfg, on_event=on_event).run()


def stats_json(s: TaskStats) -> dict:
    d = asdict(s)
    d["success_rate"] = s.success_rate
    return d


def _print_tasks() -> None:
    from .metaworld_env import metaworld_task_groups, metaworld_task_names

    for g, ts in metaworld_task_groups().items():
        print(f"{g}: {','.join(ts)}")
    print("tasks: " + ",".join(metaworld_task_names()))


# ---------------------------------------------------------------------------------------------
# CLI


def main(argv: list[str] | None = None) -> int:
    """``arvrm-collect-metaworld``; ``--help`` lists the flags (:class:`CollectConfig`'s fields),
    ``--list-tasks`` the valid task names."""
    return CollectJob.main(argv)


if __name__ == "__main__":
    sys.exit(main())
