"""``arvrm-collect-libero``: a LeRobotDataset v3 of scripted-expert LIBERO demonstrations, in the
layout of LeRobot's published LIBERO datasets.

Episodes are rolled out in LeRobot's own LIBERO env (``--env.type=arvrm_libero``, which is
``--env.type=libero`` with a subgoal reward), one init state of LIBERO's per attempt, by
``PickPlaceExpert`` (``libero_expert``). Each frame is what ``lerobot-eval`` hands a policy from that
env: the observation goes through LeRobot's ``preprocess_observation`` and the env's processor
(``LiberoProcessorStep``), and is stored as it comes out:

============================== ===================== ===========================================
dataset key                    dtype / shape         content
============================== ===================== ===========================================
``observation.images.image``   video (R, R, 3)       agent-view camera, upright (the processor's
                                                     180-degree turn applied)
``observation.images.image2``  video (R, R, 3)       wrist camera, upright
``observation.state``          float32 (8,)          eef position, eef axis-angle, gripper qpos
``action``                     float32 (7,)          the expert's action at this frame (OSC delta
                                                     pose, gripper: -1 open, +1 closed)
task                           string                LIBERO's instruction (``task.language``)
============================== ===================== ===========================================

fps 20 (LIBERO's control frequency, LeRobot's ``LiberoEnv.fps``), ``robot_type`` ``panda``. Several
suites go into one dataset as LeRobot's ``--env.task`` names them (``--suite=libero_object,libero_10
--task_ids=[0]``: task 0 of each), so one policy trains on all of them and ``lerobot-eval`` with the
same two flags evaluates every task it saw.

Attempts and episodes
---------------------
* Attempt ``a`` of a task starts from LIBERO's init state ``--first_init_state + a`` of that task
  (LeRobot's env, its ``init_state_id`` pinned), with that number as the reset seed. It succeeds
  when the env reports ``is_success`` (LeRobot's env terminates there) within the suite's
  episode limit. Only successful attempts are kept, each up to and including its successful step.
* Attempts run in order until ``--episodes_per_task`` successes or ``--max_attempts`` attempts
  (within the task's init states). The per-task success rates and every kept episode's init
  state are in ``meta/arvrm_collect_libero.json``.
* ``lerobot-eval``'s LIBERO env starts episode ``e`` from init state ``e``, so the default
  ``--first_init_state=25`` keeps an evaluation of up to 25 episodes on init states the data never
  saw; a collection that overlaps the first ones says so.
* A task whose goal the expert has no primitive for is refused before any rollout, naming the
  predicate (``libero_expert.UnsupportedGoal``): an uncovered task is never collected silently.

Resumability, locking, publication and the refusal of changed arguments are the project's job
framework's (``lerobot_arvrm.job.ResumableJob``), as for ``arvrm-collect-metaworld``: each attempt
is journaled, a killed collection resumes after its last journaled attempt, and ``<root>`` is
either absent or a complete dataset.

Evaluating on the frames it trained on: ``meta/arvrm_collect_libero.json`` records the render settings
(``rendered_look``); the summary prints them as ``lerobot-eval --env.type=arvrm_libero`` flags.

LIBERO runs in its own venv (``make libero-setup``); this module imports LIBERO only in the job.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..job import JobConfig, JobError, ResumableJob
from ..resumable import Journal, atomic_write_npz
from .metaworld_collect import CollectResult, TaskStats, stats_json

FORMAT_VERSION = 2  # 2: several suites in one dataset, each attempt journaled with its suite
FPS = 20  # LIBERO's control frequency (lerobot.envs.configs.LiberoEnv.fps)
ROBOT_TYPE = "panda"
CAMERAS = {"image": "agentview_image", "image2": "robot0_eye_in_hand_image"}  # dataset key -> LIBERO camera
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
               "gripper_qpos_left", "gripper_qpos_right"]  # fmt: skip
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "delta_roll", "delta_pitch", "delta_yaw", "gripper"]
INFO_FILE = "arvrm_collect_libero.json"  # written to <root>/meta/
_EP_KEYS = ("image", "image2", "state", "action")

__all__ = ["LiberoCollectConfig", "LiberoCollectJob", "collect", "dataset_features", "main", "rendered_look"]


class LiberoCollectError(JobError):
    """A user-facing error (bad arguments, an uncovered task, a conflicting output directory)."""


@dataclass
class LiberoCollectConfig(JobConfig):
    """Arguments of ``arvrm-collect-libero`` (draccus flags, ``-`` or ``_``)."""

    suite: str = "libero_object"
    """LIBERO suite (libero_object, libero_10, libero_spatial, libero_goal, libero_90), or several,
    comma-separated, into one dataset, as LeRobot's ``--env.task`` takes them (``libero_object,libero_10``)."""
    task_ids: list[int] | None = None
    """Tasks of each suite, by LIBERO's index (``--task_ids=[0,3]``), as LeRobot's ``--env.task_ids``;
    default: every task."""
    episodes_per_task: int = 20
    """Successful episodes to keep per task."""
    max_attempts: int = 25
    """Init states tried per task, at most (LIBERO has 50 per task)."""
    first_init_state: int = 25
    """The first of LIBERO's init states tried; lerobot-eval evaluates from init state 0 on."""
    resolution: int = 256
    """Square camera image size, both cameras (LeRobot's published LIBERO datasets: 256)."""
    video: bool = True
    """Store the cameras as MP4 video (True) or as PNG images in the parquet (False)."""
    root: str | Path | None = None
    """Output directory; default ``$HF_LEROBOT_HOME/<repo_id>`` as for LeRobotDataset."""
    repo_id: str = "local/libero"


def dataset_features(resolution: int, video: bool) -> dict[str, dict]:
    """The ``LeRobotDataset.create`` features of the collected dataset (LeRobot's LIBERO layout)."""
    camera = {"dtype": "video" if video else "image", "shape": (resolution, resolution, 3),
              "names": ["height", "width", "channels"]}  # fmt: skip
    return {
        **{f"observation.images.{key}": dict(camera) for key in CAMERAS},
        "observation.state": {"dtype": "float32", "shape": (8,), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (7,), "names": list(ACTION_NAMES)},
    }


def rendered_look(root: str | Path) -> dict[str, Any] | None:
    """The ``arvrm_libero`` env fields that render frames as the dataset at ``root`` was rendered
    (``observation_height``, ``observation_width``, ``camera_name``), or ``None`` when it has no
    ``meta/arvrm_collect_libero.json``."""
    path = Path(root) / "meta" / INFO_FILE
    if not path.is_file():
        return None
    made = json.loads(path.read_text())["fingerprint"]
    return {"observation_height": int(made["resolution"]), "observation_width": int(made["resolution"]),
            "camera_name": ",".join(CAMERAS.values())}  # fmt: skip


def env_flags(look: dict[str, Any], suite: str) -> list[str]:
    return ["--env.type=arvrm_libero", f"--env.task={suite}", *(f"--env.{k}={v}" for k, v in look.items())]


def policy_frame(observation: dict, env_preprocessor, task: str) -> dict[str, np.ndarray]:
    """One vector-env observation (batch of 1) as ``lerobot-eval`` hands it to a policy, through
    LeRobot's ``preprocess_observation`` and the env's processor: ``{"image", "image2"}``, the
    upright uint8 camera frames (H, W, 3), and ``"state"``, the 8-D state."""
    import torch
    from lerobot.envs.utils import preprocess_observation

    processed = env_preprocessor({**preprocess_observation(observation), "task": [task]})
    frame = {"state": processed["observation.state"][0].numpy().astype(np.float32)}
    for key in CAMERAS:
        image = processed[f"observation.images.{key}"][0]  # (3, H, W) float in [0, 1]
        frame[key] = (image.permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
    return frame


def rollout(vec, env_preprocessor, init_state: int) -> tuple[bool, dict[str, np.ndarray]]:
    """One expert episode from LIBERO's init state ``init_state`` in ``vec`` (an ``arvrm_libero``
    vector env of one task, one sub-env): (success, {the ``policy_frame`` keys and ``"action"``,
    the action taken at each frame, stacked over the episode})."""
    from .libero_expert import PickPlaceExpert

    env = vec.envs[0].unwrapped  # LeRobot's LiberoEnv
    env.init_state_id = init_state  # LeRobot's env takes its init states in turn; pin which
    observation, _ = vec.reset(seed=[init_state])
    problem = env._env.env
    expert = PickPlaceExpert()
    expert.reset(problem)
    frames: dict[str, list] = {key: [] for key in _EP_KEYS}
    success = False
    for _ in range(env._max_episode_steps):
        action = expert.act(problem)
        for key, value in policy_frame(observation, env_preprocessor, env.task_description).items():
            frames[key].append(value)
        frames["action"].append(action)
        observation, _, terminated, _, info = vec.step(action[None])
        if terminated[0]:
            success = bool(info["is_success"][0])
            break
    return success, {key: np.stack(values) for key, values in frames.items()}


class LiberoCollectJob(ResumableJob[CollectResult]):
    """``arvrm-collect-libero`` as a :class:`~lerobot_arvrm.job.ResumableJob`: units are attempts
    (task, init state)."""

    tool = "arvrm-collect-libero"
    what = "collection"
    error = LiberoCollectError
    config_class = LiberoCollectConfig
    info_path = f"meta/{INFO_FILE}"
    work_suffix = "libero-collect-work"
    format_version = FORMAT_VERSION

    @classmethod
    def setup_process(cls) -> None:
        super().setup_process()
        os.environ.setdefault("MUJOCO_GL", "egl")

    def prepare(self) -> Path:
        from lerobot.utils.constants import HF_LEROBOT_HOME

        from .libero_setup import LiberoSetupError, check_libero

        cfg = self.cfg
        for ok, message in (
            (cfg.episodes_per_task >= 1, "--episodes_per_task must be >= 1"),
            (cfg.max_attempts >= cfg.episodes_per_task, "--max_attempts must be >= --episodes_per_task"),
            (cfg.first_init_state >= 0, "--first_init_state must be >= 0"),
            (cfg.resolution >= 8, "--resolution must be >= 8"),
            (cfg.task_ids is None or len(cfg.task_ids) > 0, "--task_ids=[] names no task; leave it out for every task"),
            (bool(self.suites), f"--suite={cfg.suite!r} names no suite; pass one, or several comma-separated"),
        ):
            if not ok:
                raise LiberoCollectError(message)
        try:  # before LIBERO is imported: it would try a hub download of missing assets
            check_libero()
        except LiberoSetupError as e:
            raise LiberoCollectError(str(e)) from None
        self.tasks = self._covered_tasks()
        root = Path(cfg.root) if cfg.root is not None else Path(HF_LEROBOT_HOME) / cfg.repo_id
        self.root = root.expanduser().absolute()
        return self.root

    def _covered_tasks(self) -> dict[tuple[str, int], dict]:
        """``{(suite, task id): {"name", "language"}}`` of the requested tasks, suite by suite in the
        given order and by id, every one checked before any rollout: a known suite and id, a goal the
        expert covers, enough init states."""
        from libero.libero import benchmark

        from .libero_expert import UnsupportedGoal, goal_steps_of_bddl

        cfg = self.cfg
        suites = benchmark.get_benchmark_dict()
        tasks, uncovered = {}, []
        for name in self.suites:
            if name not in suites:
                raise LiberoCollectError(f"--suite={cfg.suite}: {name!r} is not a LIBERO suite; one of {sorted(suites)}")
            suite = suites[name]()
            ids = list(range(suite.n_tasks)) if cfg.task_ids is None else sorted(set(cfg.task_ids))
            if bad := [i for i in ids if not 0 <= i < suite.n_tasks]:
                raise LiberoCollectError(f"--task_ids: {bad} not in {name}'s 0..{suite.n_tasks - 1}")
            for i in ids:
                task = suite.get_task(i)
                try:
                    goal_steps_of_bddl(suite.get_task_bddl_file_path(i))
                except UnsupportedGoal as e:
                    uncovered.append(f"{name} {i} ({task.language!r}: {e})")
                    continue
                init_states = len(suite.get_task_init_states(i))
                if cfg.first_init_state + cfg.max_attempts > init_states:
                    raise LiberoCollectError(f"--first_init_state={cfg.first_init_state} --max_attempts={cfg.max_attempts}: task {i} "
                                             f"of {name} has init states 0..{init_states - 1}")  # fmt: skip
                tasks[name, i] = {"name": task.name, "language": task.language}
        if uncovered:
            covered = sorted({i for _, i in tasks})
            raise LiberoCollectError(
                f"the scripted expert cannot do these tasks of {cfg.suite}: " + "; ".join(uncovered)
                + f". Pass --task_ids={covered} for the ones it covers." * bool(covered)
            )
        return tasks

    @property
    def suites(self) -> list[str]:
        """``--suite``'s suites, in order, each once."""
        return list(dict.fromkeys(s.strip() for s in self.cfg.suite.split(",") if s.strip()))

    def settings(self) -> dict:
        from .libero_expert import EXPERT_VERSION

        cfg = self.cfg
        return {"repo_id": cfg.repo_id, "suite": ",".join(self.suites), "task_ids": sorted({i for _, i in self.tasks}), "episodes_per_task": cfg.episodes_per_task,
                "max_attempts": cfg.max_attempts, "first_init_state": cfg.first_init_state, "resolution": cfg.resolution,
                "video": cfg.video, "cameras": dict(CAMERAS), "fps": FPS, "expert_version": EXPERT_VERSION}  # fmt: skip

    def packages(self) -> tuple[str, ...]:
        return ("lerobot", "hf-libero", "mujoco", "robosuite")

    def unit_key(self, entry: dict) -> tuple[str, int, int]:
        bool(entry["success"]), int(entry["n_frames"])
        return str(entry["suite"]), int(entry["task_id"]), int(entry["init_state"])

    def execute(self, work: Path, journal: Journal) -> tuple[Path, dict, CollectResult]:
        cfg = self.cfg
        stats = {key: TaskStats(task=t["name"], description=t["language"]) for key, t in self.tasks.items()}
        kept: dict[tuple[str, int], list[dict]] = {key: [] for key in self.tasks}
        self.attempts_run = self.attempts_resumed = 0
        bar = self.bar(total=len(self.tasks) * cfg.episodes_per_task, desc="episodes", unit="ep")
        try:
            for suite, task_id in self.tasks:
                self._collect_task(suite, task_id, stats[suite, task_id], kept[suite, task_id], journal, work, bar)
        finally:
            bar.close()
        for (suite, task_id), st in stats.items():
            if st.episodes < cfg.episodes_per_task:
                print(f"warning: {suite} task {task_id} ({st.description!r}): only {st.episodes}/"
                      f"{cfg.episodes_per_task} successful episodes in {st.attempts} init states")  # fmt: skip
        if not any(kept.values()):
            raise LiberoCollectError("No successful episode was collected; nothing to write.")
        with self.dataset_build(work) as build:
            self._build_dataset(kept, stats, work, build)
        info = {
            "tasks": {f"{suite}/{i}": stats_json(s) for (suite, i), s in stats.items()},
            "episodes": [{"episode_index": n, "suite": e["suite"], "task_id": e["task_id"], "init_state": e["init_state"],
                          "length": e["n_frames"]} for n, e in enumerate(e for key in self.tasks for e in kept[key])],  # fmt: skip
        }
        result = self.result_from_info(info, already_complete=False)
        result.attempts_run, result.attempts_resumed = self.attempts_run, self.attempts_resumed
        return build, info, result

    def _collect_task(self, suite: str, task_id: int, st: TaskStats, kept: list, journal: Journal, work: Path, bar) -> None:
        """Init states of one task in order until enough successes: journaled ones replayed, others run."""
        from .libero_env import ArvrmLiberoEnvConfig
        from .libero_expert import UnsupportedGoal

        cfg, vec = self.cfg, None
        env_cfg = ArvrmLiberoEnvConfig(task=suite, task_ids=[task_id], observation_height=cfg.resolution,
                                       observation_width=cfg.resolution)  # fmt: skip
        env_preprocessor = env_cfg.get_env_processors()[0]
        try:
            for init_state in range(cfg.first_init_state, cfg.first_init_state + cfg.max_attempts):
                if st.episodes >= cfg.episodes_per_task:
                    break
                entry = journal.entries.get((suite, task_id, init_state))
                path = _episode_path(work, suite, task_id, init_state)
                if entry is not None and entry["success"] and not _readable(path, entry["n_frames"]):
                    journal.drop((suite, task_id, init_state))  # a journaled success must have its file
                    entry = None
                if entry is None:
                    if vec is None:  # one env per task: LIBERO rebuilds the scene at every (hard) reset
                        vec = env_cfg.create_envs(n_envs=1)[suite][task_id]
                    try:
                        success, episode = rollout(vec, env_preprocessor, init_state)
                    except UnsupportedGoal as e:  # a target the scene turned out not to have
                        raise LiberoCollectError(f"{suite} task {task_id}: {e}; leave it out of --task_ids") from None
                    if success:
                        atomic_write_npz(path, episode)
                    entry = {"suite": suite, "task_id": task_id, "init_state": init_state, "success": success,
                             "n_frames": len(episode["action"]) if success else 0}  # fmt: skip
                    journal.append(entry)
                    self.attempts_run += 1
                else:
                    self.attempts_resumed += 1
                st.count(entry["success"], entry["n_frames"], init_state)
                if entry["success"]:
                    kept.append(entry)
                    bar.update(1)
                bar.set_postfix(task=f"{suite}/{task_id}", init_state=init_state, ok=f"{st.successes}/{st.attempts}")
                self.event("attempt", entry)
            bar.update(cfg.episodes_per_task - st.episodes)
        finally:
            if vec is not None:
                vec.close()

    def _build_dataset(self, kept: dict[tuple[str, int], list[dict]], stats: dict[tuple[str, int], TaskStats], work: Path,
                       build: Path) -> None:
        cfg = self.cfg
        ds = self.create_dataset(build, video=cfg.video, longest_episode=max(e["n_frames"] for v in kept.values() for e in v),
                                 repo_id=cfg.repo_id, fps=FPS, features=dataset_features(cfg.resolution, cfg.video),
                                 robot_type=ROBOT_TYPE)  # fmt: skip
        bar = self.bar(total=sum(len(v) for v in kept.values()), desc="writing", unit="ep")
        try:
            for key, entries in kept.items():
                for entry in entries:
                    with np.load(_episode_path(work, *key, entry["init_state"])) as episode:
                        episode = {key: episode[key] for key in _EP_KEYS}
                    for t in range(entry["n_frames"]):
                        ds.add_frame({"observation.images.image": episode["image"][t], "observation.images.image2": episode["image2"][t],
                                      "observation.state": episode["state"][t], "action": episode["action"][t],
                                      "task": stats[key].description})  # fmt: skip
                    ds.save_episode()
                    bar.update(1)
        finally:
            bar.close()
        ds.finalize()

    def result_from_info(self, info: dict, already_complete: bool = True) -> CollectResult:
        return CollectResult.from_info(self.root, self.cfg.repo_id, info, already_complete)

    def print_summary(self, res: CollectResult, elapsed: float) -> None:
        print(f"\nLIBERO expert collection ({','.join(self.suites)}) -> {res.root} (repo_id {res.repo_id})")
        width = max(len(key) for key in res.tasks)
        print(f"{'task':>{width}s} {'success':>9s} {'episodes':>8s} {'frames':>7s}  instruction")
        for key, s in res.tasks.items():
            print(f"{key:>{width}s} {s.successes:4d}/{s.attempts:<4d} {s.episodes:8d} {s.frames:7d}  {s.description}")
        look = rendered_look(res.root)
        print("evaluate a policy trained on it on frames rendered as these: lerobot-eval " + " ".join(env_flags(look, ",".join(self.suites))))
        first = self.cfg.first_init_state
        print(f"its episodes start from LIBERO's init states {first}..{first + self.cfg.max_attempts - 1}; lerobot-eval's "
              f"episode e starts from init state e, so --eval.n_episodes={first} or fewer evaluates on init states it never saw"
              if first else "its episodes start from LIBERO's init states 0..: lerobot-eval's episode e starts from init state e, "
              "so an evaluation of this task repeats the training's start states (--first_init_state moves them)")  # fmt: skip
        if not res.already_complete:
            print(f"attempts simulated: {res.attempts_run} (+{res.attempts_resumed} from the journal); total {elapsed:.1f} s")


def _episode_path(work: Path, suite: str, task_id: int, init_state: int) -> Path:
    return work / "episodes" / suite / f"task_{task_id:03d}" / f"init_{init_state:03d}.npz"


def _readable(path: Path, n_frames: int) -> bool:
    try:
        with np.load(path) as episode:
            return all(len(episode[key]) == n_frames for key in _EP_KEYS)
    except Exception:  # noqa: BLE001 - a lost or torn file: the attempt is run again
        return False


def collect(cfg: LiberoCollectConfig, *, on_event: Callable[[str, dict], None] | None = None) -> CollectResult:
    """Collect (or resume collecting) the dataset ``cfg`` describes; ``on_event("attempt", entry)``
    is called after each journaled attempt (tests raise from it to simulate a kill)."""
    return LiberoCollectJob(cfg, on_event=on_event).run()


def main(argv: list[str] | None = None) -> int:
    """``arvrm-collect-libero``; ``--help`` lists the flags (:class:`LiberoCollectConfig`'s fields)."""
    return LiberoCollectJob.main(argv)


if __name__ == "__main__":
    sys.exit(main())
