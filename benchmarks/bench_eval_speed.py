"""Evaluation speed on Meta-World: the first wave's ``lerobot-eval --eval.batch_size=1`` vs today's.

Runs LeRobot's own ``lerobot-eval`` entry point (``eval_main``, with the CLI arguments below) once
per path, each in a fresh process (nothing warm from the path before), on the same checkpoint,
tasks and eval seeds, one after the other:

* ``batch 1, 500 steps, MSAA + reflections``: ``--eval.batch_size=1 --env.episode_length=500
  --env.multisamples=4 --env.reflections=true``, the demo's old evaluation (every failed episode
  runs Meta-World's 500 steps, rendered as MuJoCo's defaults render);
* ``batch N, task caps, MSAA``: ``--eval.batch_size=N``, each task's expert-derived episode cap,
  reflections off (the same pixels from corner2) and ``--env.multisamples=4``: the frames the old
  path renders, so a checkpoint trained on data collected with MuJoCo's anti-aliasing sees the
  same images and the success rates must agree episode by episode;
* ``batch N, task caps, fast render``: ``arvrm_metaworld``'s defaults (anti-aliasing off too): the
  speed of evaluating a checkpoint trained on data collected with the same defaults. Its success
  rate is reported, but only counts for such a checkpoint.

All with ``--eval.use_async_envs=false``. ``--async-envs`` adds the ``MSAA`` path with LeRobot's
default, one subprocess per env of a batch (its env steps are not counted: the counter below only
sees envs in the process that runs ``eval_main``).

With ``--baseline-ref REF`` it also runs both batched paths on the code of git ref ``REF`` (its
``src``, from ``git archive``, first on ``PYTHONPATH``): what the commits since ``REF`` changed, on
the same checkpoint and seeds, in the same run.

It reports the wall time, the env steps run with the policy in the loop (calls of the env's own
``step``; the sub-envs of a batch whose episode ended are frozen and not stepped), env steps/s,
episodes/s and the success rate of each path.

    python benchmarks/bench_eval_speed.py --checkpoint outputs/.../pretrained_model \
        --tasks button-press-topdown-v3,drawer-open-v3 --episodes 4 --batch-size 4 [--baseline-ref REF] [--async-envs]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ASYNC = "--eval.use_async_envs=true"  # LeRobot's default: one subprocess per env of a batch


def run_path(checkpoint: Path, tasks: str, episodes: int, batch_size: int, episode_length: int | None, seed: int,
             extra: tuple[str, ...] = ()) -> dict:  # fmt: skip
    """One ``lerobot-eval`` run in this process (``run_path_on`` starts one per path); wall time, env
    steps and its eval_info."""
    from lerobot.scripts import lerobot_eval
    from lerobot.utils.import_utils import register_third_party_plugins

    from lerobot_arvrm.envs import metaworld_sim

    register_third_party_plugins()
    env_cls = metaworld_sim.ArvrmMetaworldGymEnv
    steps = [0]
    original_step = env_cls.step

    def counted_step(self, action):  # the benchmark's counter: lerobot-eval reports no episode lengths
        steps[0] += 1
        return original_step(self, action)

    counted = ASYNC not in extra  # the counter does not see the steps of envs in subprocesses
    out = Path(tempfile.mkdtemp(prefix="bench_eval_"))
    argv = [
        "lerobot-eval", f"--policy.path={checkpoint}", "--env.type=arvrm_metaworld", f"--env.task={tasks}",
        f"--eval.n_episodes={episodes}", f"--eval.batch_size={batch_size}", "--policy.device=cpu",
        *(["--eval.use_async_envs=false"] if counted else []), f"--seed={seed}", f"--output_dir={out / 'eval'}",
        *([f"--env.episode_length={episode_length}"] if episode_length is not None else []), *extra,
    ]  # fmt: skip
    env_cls.step = counted_step
    saved_argv, sys.argv = sys.argv, argv
    start = time.perf_counter()
    try:
        lerobot_eval.eval_main()
    finally:
        sys.argv = saved_argv
        env_cls.step = original_step
    wall = time.perf_counter() - start
    info = json.loads((out / "eval" / "eval_info.json").read_text())
    return {
        "argv": argv[1:],
        "wall_s": wall,
        "env_steps": steps[0] if counted else None,
        "env_steps_per_s": steps[0] / wall if counted else None,
        "episodes_per_s": info["overall"]["n_episodes"] / wall,
        "success_pc": info["overall"]["pc_success"],
        "per_task_success_pc": {t["task_group"]: 100.0 * sum(t["metrics"]["successes"]) / len(t["metrics"]["successes"]) for t in info["per_task"]},
        "successes": {t["task_group"]: [bool(x) for x in t["metrics"]["successes"]] for t in info["per_task"]},
        "n_episodes": info["overall"]["n_episodes"],
    }


def run_path_on(src: Path, *path_args) -> dict:
    """``run_path(*path_args)`` in a fresh process that imports ``lerobot_arvrm`` from ``src``."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(src), os.environ.get("PYTHONPATH")]))}
    task = json.dumps([str(path_args[0]), *path_args[1:]])
    done = subprocess.run([sys.executable, __file__, "--worker", task], env=env, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{src}: exit {done.returncode}\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if not result.pop("module_file").startswith(str(src)):
        raise RuntimeError(f"the worker did not import lerobot_arvrm from {src}")
    return result


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main() -> None:
    from provenance import cpu_name, src_at

    if sys.argv[1:2] == ["--worker"]:  # one path, in the process run_path_on started
        import lerobot_arvrm

        checkpoint, *rest = json.loads(sys.argv[2])
        result = run_path(Path(checkpoint), *rest[:5], tuple(rest[5]))
        print(json.dumps({**result, "module_file": lerobot_arvrm.__file__}))
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model directory")
    parser.add_argument("--tasks", default="button-press-topdown-v3,drawer-open-v3")
    parser.add_argument("--episodes", type=int, default=4, help="per task, the same seeds for both paths")
    parser.add_argument("--batch-size", type=int, default=4, help="the new path's --eval.batch_size")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--baseline-ref", help="also run the batched paths on this git ref's code")
    parser.add_argument("--async-envs", action="store_true", help=f"also run the checkpoint's look with {ASYNC}")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    old_render = ("--env.multisamples=4", "--env.reflections=true")
    same_look, fast = f"batch {args.batch_size}, task caps, MSAA", f"batch {args.batch_size}, task caps, fast render"
    paths = {
        "batch 1, 500 steps, MSAA + reflections": (1, 500, old_render),
        same_look: (args.batch_size, None, ("--env.multisamples=4",)),
        fast: (args.batch_size, None, ()),
    }
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        # Every path in a fresh process (nothing warm from the path before), on this tree's code
        # or on the baseline's.
        code = {name: ROOT / "src" for name in paths}
        if args.baseline_ref:
            baseline = src_at(args.baseline_ref, Path(tmp))
            for name in (same_look, fast):
                paths[f"{name}, code of {args.baseline_ref}"] = paths[name]
                code[f"{name}, code of {args.baseline_ref}"] = baseline
        if args.async_envs:  # last: its ten subprocesses leave the load high for a while
            paths[f"{same_look}, one subprocess per env"] = (args.batch_size, None, ("--env.multisamples=4", ASYNC))
            code[f"{same_look}, one subprocess per env"] = ROOT / "src"
        for name, (batch, length, extra) in paths.items():
            before = uptime()
            results[name] = run_path_on(code[name], args.checkpoint, args.tasks, args.episodes, batch, length, args.seed, extra)
            results[name]["uptime_before"], results[name]["uptime_after"] = before, uptime()
    base, *_ = results.values()
    lines = [
        "# Meta-World evaluation speed: batch 1, 500 steps, MuJoCo's render defaults vs batched, capped, fast render",
        "",
        f"`benchmarks/bench_eval_speed.py --checkpoint {args.checkpoint.name} --tasks {args.tasks} --episodes "
        f"{args.episodes} --batch-size {args.batch_size}"
        f"{f' --baseline-ref {args.baseline_ref}' if args.baseline_ref else ''}{' --async-envs' if args.async_envs else ''}`: LeRobot's `lerobot-eval` (`eval_main`), a fresh process "
        f"per path, one path after the other, same checkpoint and eval seeds, CPU {cpu_name()} ({os.cpu_count()} cores).",
        "",
        "| path | wall s | env steps | env steps/s | episodes/s | success | load before / after |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for name, r in results.items():
        load = lambda u: u.split("load average:")[-1].strip()  # noqa: E731
        steps = "- | -" if r["env_steps"] is None else f"{r['env_steps']} | {r['env_steps_per_s']:.1f}"
        lines.append(
            f"| {name} | {r['wall_s']:.0f} | {steps} | {r['episodes_per_s']:.3f} | "
            f"{r['success_pc']:.1f}% of {r['n_episodes']} | {load(r['uptime_before'])} / {load(r['uptime_after'])} |"
        )
    lines.append("")
    for name, r in list(results.items())[1:]:
        steps = "" if r["env_steps"] is None else f"env steps/s x{r['env_steps_per_s'] / base['env_steps_per_s']:.2f}, "
        lines.append(f"{name} vs {next(iter(results))}: {steps}episodes/s x{r['episodes_per_s'] / base['episodes_per_s']:.2f}.")
    lines += ["", "Successes per eval episode (seeds in order; 1 = success):", ""]
    lines += [f"- {name}: " + "; ".join(f"{t} {''.join('1' if x else '0' for x in s)}" for t, s in r["successes"].items())
              for name, r in results.items()]  # fmt: skip
    lines.append("")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "eval_speed.md").write_text("\n".join(lines))
    (args.out / "eval_speed.json").write_text(json.dumps({"args": vars(args), "paths": results}, indent=2, default=str))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
