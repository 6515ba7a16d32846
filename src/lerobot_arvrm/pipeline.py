"""The steps of AR-VRM's whole method, each one of the package's or LeRobot's own commands.

Used by the main job (``arvrm-demo``) and by the ablation experiment (``arvrm-experiment``).
Every step prints its command before it runs it, so a run doubles as a recipe, and every step is
resumable: it is skipped when its output is complete, the data commands resume from their
journals and training resumes from its last checkpoint.

A training is reused or resumed only when it was made by the same recipe (``training_recipe``:
the arguments, the step budget, the config file's content, the identity of every dataset and
checkpoint it reads, the versions of the packages and this package's code), recorded beside its
directory when it starts; anything else is refused with the fields that differ, or, with
``keyed=True``, trained in a directory of its own.
"""

from __future__ import annotations

import ast
import contextlib
import functools
import hashlib
import json
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from .config_files import config_path
from .resumable import SIDECAR_GLOB, atomic_write_json, dataset_digest, file_digest, fingerprint_diff, installed_versions

SMALL_CPU_CONFIG = config_path("arvrm_small_cpu")
# Episodes of a task evaluated side by side: one policy call acts for all of them
# (benchmarks/results/eval_speed.md measures the speed-up on a 2-core CPU). In this process
# (--eval.use_async_envs=false): a subprocess per env costs more to start than it saves on 2 cores.
EVAL_BATCH_SIZE = 10
_LOG_LINE = re.compile(r"step:(\S+) .*?loss:(\S+)(.*)")
_METRIC = re.compile(r"(\w+):(-?[\d.]+(?:e-?\d+)?)")


def bin_path(name: str) -> str:
    """A console script of this environment (the venv's, even when it is not on PATH)."""
    return str(Path(sys.executable).parent / name)


def run(cmd: list[str], log: Path | None = None) -> None:
    """Run ``cmd``, streaming its output; with ``log``, also append the output to that file.

    The command and everything it starts die with this process (``job.in_own_process_group``): a
    killed demo or experiment leaves no training running on into a directory its rerun trains in
    again, and no DataLoader worker behind.
    """
    from .job import in_own_process_group

    print("\n$ " + shlex.join(cmd), flush=True)
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") if log is not None else contextlib.nullcontext() as sink:
        if sink is not None:
            sink.write("$ " + shlex.join(cmd) + "\n")
        piped = dict(stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1) if sink is not None else {}
        proc = subprocess.Popen(in_own_process_group(cmd), **piped)
        try:
            for line in proc.stdout if sink is not None else ():
                sys.stdout.write(line)
                sink.write(line)
            rc = proc.wait()
        except BaseException:
            # KeyboardInterrupt or SIGTERM's SystemExit here: SIGTERM makes the group's keeper end
            # the command's whole group (a SIGKILL of the keeper would leave the group running).
            proc.terminate()
            proc.wait()
            raise
    if rc != 0:
        raise subprocess.CalledProcessError(rc, cmd)


def trained_steps(train_dir: Path) -> int:
    step_file = train_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(step_file.read_text())["step"] if step_file.exists() else 0


def checkpoint_of(train_dir: Path) -> Path:
    return train_dir / "checkpoints" / "last" / "pretrained_model"


# Written by ``train`` into a training directory once lerobot-train has run it from step 0 to the end.
TRAINING_TIME_FILE = "arvrm_training_time.json"


def training_minutes(checkpoint: Path) -> float | None:
    """Wall-clock minutes that the training of ``checkpoint`` (a ``checkpoint_of`` directory)
    took from step 0, or None if ``train`` did not record it (a resumed or older training)."""
    record = Path(checkpoint).parent.parent.parent / TRAINING_TIME_FILE
    return json.loads(record.read_text())["minutes"] if record.is_file() else None


class TrainingMismatchError(RuntimeError):
    """A training directory that holds a training of another recipe, or of an unknown one."""


# Packages whose code shapes a checkpoint besides this one (whose own code is hashed: code_digest);
# diffusers: Diffusion Policy's noise and learning-rate schedulers (the peers extra; "?" without it).
TRAINING_PACKAGES = ("lerobot", "torch", "torchvision", "transformers", "numpy", "safetensors", "diffusers")
RECIPE_FORMAT = 1


PACKAGE = Path(__file__).parent


@functools.cache
def code_digest(package: Path = PACKAGE) -> str:
    """sha1 of what this package's code does: every module's syntax tree without its docstrings,
    and every shipped JSON file's content.

    A checkpoint or cell made by other code is not provably what this code would make, whatever
    the version number says; an edit of comments, docstrings or formatting changes nothing here.
    Computed once per process.
    """
    digest = hashlib.sha1()
    for path in sorted(p for p in package.rglob("*") if p.suffix in (".py", ".json") and "__pycache__" not in p.parts):
        if path.suffix == ".py":
            content = ast.dump(_without_docstrings(ast.parse(path.read_bytes())))
        else:
            content = json.dumps(json.loads(path.read_text()), sort_keys=True)
        digest.update(f"{path.relative_to(package).as_posix()}\0{content}\0".encode())
    return digest.hexdigest()


def _without_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and body
            and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)
        ):  # fmt: skip
            node.body = body[1:] or [ast.Pass()]
    return tree


def input_identity(path: Path) -> dict:
    """What a training reads at ``path``, as far as it shapes the checkpoint.

    A LeRobotDataset: the stamps of its files (``dataset_digest``) less the project's sidecars,
    which describe how the data was made and are read by no training. Any other directory (a
    checkpoint) or file: the content of its files.
    """
    path = Path(path)
    if (path / "meta" / "info.json").is_file():
        return {"dataset": dataset_digest(path, ignore=(f"meta/{SIDECAR_GLOB}",))}
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.is_file())
        return {"files": {p.relative_to(path).as_posix(): file_digest(p) for p in files}}
    return {"file": file_digest(path)}


def training_recipe(steps: int, args: list[str], config: Path | None) -> dict:
    """Everything that shapes the checkpoint ``train(..., steps, args, config)`` makes.

    The arguments as given, the step budget, the config file's content, the identity of every
    local path an argument names (``input_identity``: the robot and human datasets, a stage-1
    checkpoint, ...), the versions of ``TRAINING_PACKAGES`` and this package's code (``code_digest``).
    """
    paths = {}
    for arg in args:
        name, eq, value = arg.partition("=")
        if eq and name.startswith("--") and ("/" in value) and Path(value).exists():
            paths[name] = {"path": str(Path(value).resolve()), **input_identity(Path(value))}
    return {
        "format": RECIPE_FORMAT,
        "steps": steps,
        "config": None if config is None else file_digest(config),
        "args": list(args),
        "inputs": paths,
        "versions": installed_versions(TRAINING_PACKAGES),
        "code": code_digest(),
    }


def recipe_key(recipe: dict) -> str:
    """A short hash of a recipe: the name of its training's directory with ``train(..., keyed=True)``."""
    return hashlib.sha1(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:10]


def recipe_path(train_dir: Path) -> Path:
    """Where the recipe of ``train_dir`` is recorded (beside it, as its log: lerobot-train creates the directory)."""
    return train_dir.parent / f"{train_dir.name}.recipe.json"


def _check_recipe(train_dir: Path, recipe: dict) -> None:
    """Refuse to reuse or resume ``train_dir`` unless it was made by ``recipe``."""
    recorded_file = recipe_path(train_dir)
    fix = f"delete {train_dir} (and {recorded_file.name}) to train it again with these settings, or train into another directory"
    try:
        recorded = json.loads(recorded_file.read_text())
    except FileNotFoundError:
        raise TrainingMismatchError(
            f"{train_dir} holds a training but no record of the settings that made it ({recorded_file} is missing: "
            f"it was trained by an older lerobot-arvrm or by hand), so it cannot be reused as this run's: {fix}."
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise TrainingMismatchError(f"{recorded_file} is truncated or not JSON ({err}): {fix}.") from None
    if recorded != recipe:
        raise TrainingMismatchError(
            f"{train_dir} was trained with other settings than this run's: "
            f"{fingerprint_diff(recorded, recipe)}. It is neither reused nor resumed: {fix}."
        )


def _damaged_checkpoint(pretrained: Path) -> str | None:
    """What is wrong with a saved checkpoint's weight and statistics files (``None``: readable)."""
    from .checkpoint import DamagedCheckpointError, check_state_files

    if not any(pretrained.glob("*.safetensors")):
        return f"{pretrained} has no .safetensors file"
    try:
        check_state_files(pretrained)
    except DamagedCheckpointError as err:
        return f"{err.path} is truncated or damaged"
    return None


def train(
    train_dir: Path,
    steps: int,
    args: list[str],
    config: Path | None = SMALL_CPU_CONFIG,
    *,
    keyed: bool = False,
    resume_interrupted: bool = True,
) -> Path:
    """``lerobot-train --config_path=config <args>`` into ``train_dir``, resumed if interrupted.

    ``config`` None trains from ``args`` alone (a LeRobot policy with ``--policy.type=...``).

    A finished training is reused, and an interrupted one resumed, only if ``training_recipe``
    is the one recorded when it started (``<train_dir>.recipe.json``); otherwise
    ``TrainingMismatchError`` names the fields that differ. With ``keyed``, the directory is
    ``<train_dir>-<recipe_key>``: another recipe trains beside, and nothing is refused.

    A reused training whose checkpoint files are truncated is refused, or with
    ``resume_interrupted`` False trained again.

    ``resume_interrupted`` False trains an interrupted run again from step 0 (and saves only the
    final checkpoint): a fresh training of one recipe on one machine is bit-identical from run to
    run, a resumed one is not (LeRobot's resume restores the RNG state, then its new data iterator
    draws from it, so the dropout and augmentation streams after the checkpoint differ; measured
    in docs/evaluation.md "Reproducible cells"). The experiment runner needs the former.

    Returns the last checkpoint's ``pretrained_model`` directory. The output is logged to
    ``train_dir/../<name>.log`` (outside ``train_dir``, which lerobot-train wants to create).
    """
    recipe = training_recipe(steps, args, config)
    if keyed:
        train_dir = train_dir.with_name(f"{train_dir.name}-{recipe_key(recipe)}")
    log = train_dir.parent / f"{train_dir.name}.log"
    done = trained_steps(train_dir)
    if done:
        _check_recipe(train_dir, recipe)
        damaged = _damaged_checkpoint(checkpoint_of(train_dir))
        if damaged and resume_interrupted:
            raise TrainingMismatchError(f"{damaged}. The training in {train_dir} cannot be used: delete it to train it again.")
        if damaged or (done < steps and not resume_interrupted):
            why = "its last checkpoint is damaged" if damaged else "a resumed training is not the one an uninterrupted run makes"
            print(f"\n{train_dir.name}: {'damaged' if damaged else f'interrupted at step {done} of {steps}'}; "
                  f"training it again from step 0 ({why})")  # fmt: skip
            done = 0
    if done == 0:
        shutil.rmtree(train_dir, ignore_errors=True)  # a run killed before its first checkpoint
        log.unlink(missing_ok=True)
        atomic_write_json(recipe_path(train_dir), recipe)
        save_freq = max(1, steps // 4) if resume_interrupted else steps
        started = time.monotonic()
        run(
            [bin_path("lerobot-train"), *([f"--config_path={config}"] if config else []), f"--output_dir={train_dir}", f"--steps={steps}",
             f"--save_freq={save_freq}", *args],
            log,
        )  # fmt: skip
        atomic_write_json(train_dir / TRAINING_TIME_FILE, {"minutes": (time.monotonic() - started) / 60, "steps": steps})
        return checkpoint_of(train_dir)
    if done >= steps:
        print(f"\n{train_dir.name}: already trained ({done} steps, same recipe)")
    else:
        last = checkpoint_of(train_dir) / "train_config.json"
        run([bin_path("lerobot-train"), f"--config_path={last}", "--resume=true", f"--steps={steps}"], log)
    return checkpoint_of(train_dir)


def training_data_root(checkpoint: Path) -> Path:
    """The directory of ``checkpoint``'s training dataset, from its ``train_config.json`` (a relative
    ``root`` is where lerobot-train found it: relative to the current directory, as there; no
    ``root`` is LeRobot's local default, ``$HF_LEROBOT_HOME/<repo_id>``)."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    train_config = checkpoint / "train_config.json"
    dataset = json.loads(train_config.read_text())["dataset"]
    root = Path(dataset["root"]) if dataset.get("root") else Path(HF_LEROBOT_HOME) / dataset["repo_id"]
    if not root.is_dir():
        raise FileNotFoundError(
            f"{root.absolute()} (the training data of {train_config}, dataset.root={dataset.get('root')!r}) is not a "
            "directory here, so the frames to evaluate on cannot be rendered as the training frames were: run from the "
            "directory lerobot-train ran in, or pass the look (evaluate(..., look=...))"
        )
    return root


def training_data_look(checkpoint: Path) -> dict:
    """How the frames of ``checkpoint``'s training data (``training_data_root``) were rendered, as
    ``arvrm_metaworld`` env fields, from the dataset's ``meta/arvrm_collect.json``
    (``envs.metaworld_collect.rendered_look``)."""
    from .envs.metaworld_collect import INFO_FILE, rendered_look

    root = training_data_root(checkpoint)
    look = rendered_look(root)
    if look is None:
        raise FileNotFoundError(
            f"{root / 'meta' / INFO_FILE} (the training data of {checkpoint / 'train_config.json'}) does not exist, so the "
            "frames to evaluate on cannot be rendered as the training frames were: collect the data with "
            "arvrm-collect-metaworld, give an edited copy its sidecars with arvrm-carry-sidecars, or pass the look "
            "(evaluate(..., look=...))"
        )
    return look


def evaluate(
    checkpoint: Path,
    eval_dir: Path,
    tasks: str,
    episodes: int,
    *,
    seed: int = 1000,
    reuse: bool = False,
    batch_size: int = EVAL_BATCH_SIZE,
    episode_length: int | None = None,
    look: dict | None = None,
    policy_flags: tuple[str, ...] = (),
    device: str = "cpu",
    async_envs: bool = False,
) -> dict:
    """``lerobot-eval`` on ``arvrm_metaworld``; returns its eval_info.json.

    ``policy_flags`` override the checkpoint's config (``--policy.inference_head=ar``).

    The env renders with ``look`` (``arvrm_metaworld`` env fields), by default the look of the
    checkpoint's training data (``training_data_look``: resolution, camera, shadows, anti-aliasing,
    reflections). ``batch_size`` episodes of a task run side by side (``--eval.batch_size``, at most
    ``episodes``); ``episode_length`` None keeps each task's expert-derived episode cap
    (``envs/episode_caps.py``), 500 gives Meta-World's full episodes. With ``reuse``, an
    eval_info.json written after the checkpoint was saved by the same command is returned as it is
    (a rerun of a long experiment does not evaluate finished rows again).
    """
    from .envs.metaworld_collect import env_flags

    env = [
        "--env.type=arvrm_metaworld", f"--env.task={tasks}", *env_flags(training_data_look(checkpoint) if look is None else look),
        *([f"--env.episode_length={episode_length}"] if episode_length is not None else []),
    ]  # fmt: skip
    return lerobot_eval(checkpoint, eval_dir, env, episodes, seed=seed, reuse=reuse, batch_size=batch_size, policy_flags=policy_flags,
                        device=device, async_envs=async_envs)  # fmt: skip


def evaluate_libero(
    checkpoint: Path, eval_dir: Path, suite: str, task_id: int, episodes: int, *, seed: int = 1000, batch_size: int = EVAL_BATCH_SIZE,
    device: str = "cpu", async_envs: bool = False,
) -> dict:
    """``lerobot-eval`` on ``arvrm_libero`` (LeRobot's LIBERO env whose reward is the chained
    subgoal count: ``max_rewards`` per episode), task ``task_id`` of ``suite``, rendered as the
    checkpoint's training data was (``envs.libero_collect.rendered_look``); returns eval_info.json."""
    from .envs.libero_collect import INFO_FILE, env_flags, rendered_look

    root = training_data_root(checkpoint)
    look = rendered_look(root)
    if look is None:
        raise FileNotFoundError(f"{root / 'meta' / INFO_FILE} (the training data of {checkpoint}) does not exist, so the frames to "
                                "evaluate on cannot be rendered as the training frames were: collect the data with arvrm-collect-libero")  # fmt: skip
    return lerobot_eval(checkpoint, eval_dir, [*env_flags(look, suite), f"--env.task_ids=[{task_id}]"], episodes, seed=seed,
                        batch_size=batch_size, device=device, async_envs=async_envs)  # fmt: skip


def lerobot_eval(
    checkpoint: Path,
    eval_dir: Path,
    env: list[str],
    episodes: int,
    *,
    seed: int,
    reuse: bool = False,
    batch_size: int = EVAL_BATCH_SIZE,
    policy_flags: tuple[str, ...] = (),
    device: str = "cpu",
    async_envs: bool = False,
) -> dict:
    """``lerobot-eval`` of ``checkpoint`` with the ``--env.*`` flags ``env`` on ``device``, its envs
    in this process or (``async_envs``) a subprocess each; returns its eval_info.json (``reuse``:
    as ``evaluate`` says)."""
    cmd = [
        bin_path("lerobot-eval"), f"--policy.path={checkpoint}", *env,
        f"--eval.n_episodes={episodes}", f"--eval.batch_size={min(batch_size, episodes)}",
        f"--eval.use_async_envs={str(async_envs).lower()}", f"--policy.device={device}", f"--seed={seed}", f"--output_dir={eval_dir}", *policy_flags,
    ]  # fmt: skip
    info, command = eval_dir / "eval_info.json", eval_dir / "arvrm_eval_command.json"
    if (
        reuse and info.is_file() and info.stat().st_mtime > (checkpoint / "model.safetensors").stat().st_mtime
        and command.is_file() and json.loads(command.read_text()) == cmd[1:]
    ):  # fmt: skip
        print(f"\n{eval_dir.name}: reusing {info}")
        return json.loads(info.read_text())
    shutil.rmtree(eval_dir, ignore_errors=True)
    run(cmd)
    command.write_text(json.dumps(cmd[1:]))  # after the run: a killed evaluation is not reused
    return json.loads(info.read_text())


def parse_train_log(log: Path) -> list[dict[str, float]]:
    """lerobot-train's periodic log lines -> [{"step": ..., "loss": ..., "l_state": ..., ...}].

    A resumed run repeats no step (it continues after its checkpoint); a rerun after a crash
    may log a step twice, the later one wins.
    """
    rows: dict[int, dict[str, float]] = {}
    for line in log.read_text().splitlines() if log.is_file() else []:
        match = _LOG_LINE.search(line)
        if not match:
            continue
        step = _parse_count(match.group(1))
        row = {"step": step, "loss": float(match.group(2))}
        row.update({k: float(v) for k, v in _METRIC.findall(match.group(3)) if k not in ("smpl", "ep", "epch")})
        rows[step] = row
    return [rows[s] for s in sorted(rows)]


def _parse_count(text: str) -> int:
    # LeRobot abbreviates large counts: 1K, 2.5M.
    scale = {"K": 1e3, "M": 1e6, "B": 1e9}.get(text[-1], 1)
    return int(round(float(text[:-1] if scale != 1 else text) * scale))


def plot_losses(curves: dict[str, list[dict[str, float]]], path: Path, metrics: tuple[str, ...]) -> None:
    """One panel per metric, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [m for m in metrics if any(m in row for rows in curves.values() for row in rows)]
    fig, axes = plt.subplots(1, len(shown), figsize=(4.2 * len(shown), 3.2), squeeze=False)
    for ax, metric in zip(axes[0], shown, strict=True):
        for name, rows in curves.items():
            points = [(r["step"], r[metric]) for r in rows if metric in r]
            if points:
                ax.plot(*zip(*points, strict=True), label=name, linewidth=1.2)
        ax.set_title(metric)
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def success_table(results: dict[str, dict]) -> str:
    """Markdown: mean and per-task success of each run's eval_info.json."""
    tasks = sorted({task for info in results.values() for task in info["per_group"]})
    lines = [
        "| run | mean success | " + " | ".join(tasks) + " | eval episodes |",
        "|---|---:|" + "---:|" * len(tasks) + "---:|",
    ]
    for name, info in results.items():
        groups = info["per_group"]
        cells = [
            f"{groups[t]['pc_success']:.1f}% ({groups[t]['n_episodes']})" if t in groups else "-" for t in tasks
        ]
        overall = info["overall"]
        lines.append(f"| {name} | {overall['pc_success']:.1f}% | " + " | ".join(cells) + f" | {overall['n_episodes']} |")
    return "\n".join(lines)
