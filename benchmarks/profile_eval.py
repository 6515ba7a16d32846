"""Where one ``lerobot-eval`` run on Meta-World spends its time: LeRobot's own entry point under
cProfile, its wall time split into rendering, the policy, the physics, video writing and start-up.

What a row-seed of an experiment costs in evaluation is this, once per task (the runner's cells
record the minutes; this says what they buy). The split shows which part a speed-up could cut
without changing a result: a frame rendered otherwise, or an encoder run at another precision,
changes the episodes; the videos LeRobot writes (ten per run, fixed in ``eval_main``) and the
start-up do not.

    python benchmarks/profile_eval.py --checkpoint outputs/.../pretrained_model --task door-open-v3 \
        --episodes 10 [--name eval_profile]

Writes ``benchmarks/results/<name>.{md,json}``. cProfile adds its own overhead to every Python call
(the policy's forward, made of many small calls, most), so the shares, not the seconds, are the
measurement; the wall time of the same run without the profiler is ``bench_eval_speed.py``'s.
"""

import argparse
import cProfile
import json
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from provenance import cpu_name  # noqa: E402

RESULTS = Path(__file__).parent / "results"

# (part, the one function whose cumulative time is the part's), named as pstats names it: a file
# suffix and a function name. The parts do not overlap.
PARTS = [
    ("rendering the observation frames (viewer set-up included)", ("gymnasium/envs/mujoco/mujoco_env.py", "render")),
    ("the policy (select_action)", ("modeling_arvrm.py", "select_action")),
    ("physics (mj_step)", ("~", "<built-in method mujoco._functions.mj_step>")),
    ("waiting for LeRobot's video writers", ("threading.py", "join")),
    ("parsing the command line (draccus)", ("draccus/argparsing.py", "parse")),
    ("making the policy", ("lerobot/policies/factory.py", "make_policy")),
]


def cumulative(stats: pstats.Stats, file_suffix: str, name: str) -> float:
    """Cumulative seconds of the function ``name`` of the file ending ``file_suffix`` (recursive
    calls counted once, as pstats counts them)."""
    return sum(
        cum for (file, _, function), (_, _, _, cum, _) in stats.stats.items()
        if function == name and file.endswith(file_suffix)
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a pretrained_model directory")
    parser.add_argument("--task", default="door-open-v3")
    parser.add_argument("--episodes", type=int, default=10, help="episodes, all in one batch of envs")
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--name", default="eval_profile")
    args = parser.parse_args()

    from lerobot.scripts.lerobot_eval import main as lerobot_eval

    from lerobot_arvrm.precision import cpu_has_bf16

    out = Path(tempfile.mkdtemp(prefix="profile_eval_"))
    argv = [
        "lerobot-eval", f"--policy.path={args.checkpoint}", "--env.type=arvrm_metaworld", f"--env.task={args.task}",
        f"--env.observation_height={args.resolution}", f"--env.observation_width={args.resolution}",
        "--env.camera_name=corner2", "--env.shadows=false", "--env.multisamples=0", "--env.reflections=false",
        f"--eval.n_episodes={args.episodes}", f"--eval.batch_size={args.episodes}", "--eval.use_async_envs=false",
        "--policy.device=cpu", f"--seed={args.seed}", f"--output_dir={out / 'eval'}",
    ]  # fmt: skip
    sys.argv = argv
    profile = cProfile.Profile()
    started = time.perf_counter()
    profile.runcall(lerobot_eval)
    wall = time.perf_counter() - started
    stats = pstats.Stats(profile)
    info = json.loads((out / "eval" / "eval_info.json").read_text())

    parts = {part: cumulative(stats, *function) for part, function in PARTS}
    parts["the rest (env bookkeeping, LeRobot's loop, imports)"] = wall - sum(parts.values())
    result = {
        "command": "python benchmarks/profile_eval.py " + " ".join(_own_args(args)),
        "lerobot_eval_args": argv[1:],
        "wall_s": wall,
        "episodes": info["overall"]["n_episodes"],
        "pc_success": info["overall"]["pc_success"],
        "parts_s": parts,
        "cpu": f"{cpu_name()} ({os.cpu_count()} cores, {'with' if cpu_has_bf16() else 'without'} bf16 matmuls, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')})",
        "load_average": os.getloadavg(),
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{args.name}.json").write_text(json.dumps(result, indent=1) + "\n")
    lines = [
        "# Where one lerobot-eval run spends its time (under cProfile)",
        "",
        f"Command: `{result['command']}`: LeRobot's `eval_main` on `{args.task}`, {args.episodes} episodes in one "
        f"batch of envs at {args.resolution} px, fast render, one process, on {result['cpu']}; load average "
        f"{', '.join(f'{x:.2f}' for x in result['load_average'])} at the end.",
        "",
        "| part | s | share |",
        "|---|---:|---:|",
        *(f"| {part} | {s:.1f} | {s / wall:.0%} |" for part, s in parts.items()),
        f"| total (wall, profiled) | {wall:.1f} | 100% |",
        "",
        f"Success {result['pc_success']:.0f}% of {result['episodes']} episodes.",
    ]
    (RESULTS / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _own_args(args: argparse.Namespace) -> list[str]:
    return [f"--{k.replace('_', '-')}={v}" for k, v in vars(args).items()]


if __name__ == "__main__":
    main()
