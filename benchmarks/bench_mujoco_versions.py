"""Does Meta-World simulate and render the same under another MuJoCo? (Issue 22: can one mujoco
version serve both Meta-World, pinned at 3.8.1, and LIBERO, whose hf-libero needs mujoco < 3.4?)

``record`` runs the scripted expert of each task from each reset seed in ``--env.type=arvrm_metaworld``
(128 px, the fast render defaults the project's data uses) under whatever MuJoCo the interpreter
imports, to 10 steps past its first success or its cap, and saves every step's 39-d state, reward and success flag and three frames per episode.
``compare`` reads two recordings and writes ``benchmarks/results/<name>.{md,json}``: per task, the
episodes whose states are bit-identical at every step, the first step where they part, the largest
state difference, the success steps, and how far the frames differ.

    python benchmarks/bench_mujoco_versions.py record --out /tmp/mj/reference.npz
    pip install --no-deps --target /tmp/mj33 mujoco==3.3.7
    PYTHONPATH=/tmp/mj33 python benchmarks/bench_mujoco_versions.py record --out /tmp/mj/other.npz
    python benchmarks/bench_mujoco_versions.py compare /tmp/mj/reference.npz /tmp/mj/other.npz --name mujoco_versions
"""

import argparse
import json
import os
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

RESULTS = Path(__file__).parent / "results"
POST_SUCCESS_STEPS = 10  # an episode is recorded up to 10 steps past its first success, as the collector does
TASKS = "button-press-topdown-v3,door-open-v3,plate-slide-v3,drawer-close-v3,drawer-open-v3,reach-v3,push-v3,pick-place-v3"


def record(tasks: list[str], seeds: list[int], out: Path) -> None:
    import mujoco
    from lerobot.envs.metaworld import TASK_POLICY_MAPPING

    from lerobot_arvrm.envs.metaworld_sim import make_gym_env
    from lerobot_arvrm.precision import cpu_name

    arrays = {}
    for task in tasks:
        for seed in seeds:
            env = make_gym_env(task, reset_on_success=False)
            expert = TASK_POLICY_MAPPING[task]()
            states, rewards, successes, frames = [], [], [], []
            try:
                obs, _ = env.reset(seed=seed)
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
                    for _ in range(env._max_episode_steps):
                        states.append(env.last_raw_obs.copy())
                        frames.append(obs["pixels"])
                        action = np.clip(expert.get_action(env.last_raw_obs), -1, 1).astype(np.float32)
                        obs, reward, _, truncated, info = env.step(action)
                        rewards.append(reward)
                        successes.append(bool(info["is_success"]))
                        if truncated or any(successes[:-POST_SUCCESS_STEPS]):
                            break
            finally:
                env.close()
            key = f"{task}/{seed}"
            arrays[f"{key}/states"] = np.stack(states)
            arrays[f"{key}/rewards"] = np.asarray(rewards)
            arrays[f"{key}/successes"] = np.asarray(successes)
            arrays[f"{key}/frames"] = np.stack([frames[0], frames[len(frames) // 2], frames[-1]])
            print(f"{key}: {len(states)} steps, first success {successes.index(True) if any(successes) else None}", flush=True)
    arrays["meta"] = np.asarray(json.dumps({"mujoco": mujoco.__version__, "cpu": cpu_name(), "tasks": tasks, "seeds": seeds}))
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    print(f"wrote {out} (mujoco {mujoco.__version__})")


def compare(reference: Path, other: Path, name: str) -> None:
    a, b = np.load(reference), np.load(other)
    meta_a, meta_b = json.loads(str(a["meta"])), json.loads(str(b["meta"]))
    rows = {}
    for task in meta_a["tasks"]:
        row = rows.setdefault(task, {"episodes": 0, "identical": 0, "first_divergence": [], "max_state_difference": 0.0,
                                     "success_steps": [], "frame_mean_abs_difference": []})  # fmt: skip
        for seed in meta_a["seeds"]:
            key = f"{task}/{seed}"
            sa, sb = a[f"{key}/states"], b[f"{key}/states"]
            n = min(len(sa), len(sb))
            parted = np.flatnonzero(np.any(sa[:n] != sb[:n], axis=1))
            first = int(parted[0]) if len(parted) else (None if len(sa) == len(sb) else n)
            row["episodes"] += 1
            row["identical"] += first is None
            row["first_divergence"].append(first)
            row["max_state_difference"] = max(row["max_state_difference"], float(np.abs(sa[:n] - sb[:n]).max()))
            success = [int(np.argmax(x)) if x.any() else None for x in (a[f"{key}/successes"], b[f"{key}/successes"])]
            row["success_steps"].append(success)
            row["frame_mean_abs_difference"].append(float(np.abs(a[f"{key}/frames"].astype(int) - b[f"{key}/frames"]).mean()))
    result = {"reference": meta_a, "other": meta_b, "tasks": rows}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    lines = [f"# Meta-World under MuJoCo {meta_b['mujoco']} against {meta_a['mujoco']}", "",
             f"`python benchmarks/bench_mujoco_versions.py compare {reference.name} {other.name}`: the scripted expert of each task "
             f"from reset seeds {meta_a['seeds']}, `--env.type=arvrm_metaworld` at 128 px (fast render), recorded on "
             f"{meta_a['cpu']} ({meta_a['mujoco']}) and {meta_b['cpu']} ({meta_b['mujoco']}).", "",
             "| task | episodes with bit-identical states | first step where the states part | largest state difference | "
             "first success step (reference, other) | frames: mean abs difference of 255 |",
             "|---|---:|---|---:|---|---:|"]  # fmt: skip
    for task, r in rows.items():
        lines.append(f"| {task} | {r['identical']}/{r['episodes']} | {', '.join('-' if f is None else str(f) for f in r['first_divergence'])} | "
                     f"{r['max_state_difference']:.3g} | {'; '.join(f'{x}, {y}' for x, y in r['success_steps'])} | "
                     f"{max(r['frame_mean_abs_difference']):.2f} |")  # fmt: skip
    (RESULTS / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("--out", type=Path, required=True)
    rec.add_argument("--tasks", default=TASKS)
    rec.add_argument("--seeds", default="1000,1001,1002")
    cmp_ = sub.add_parser("compare")
    cmp_.add_argument("reference", type=Path)
    cmp_.add_argument("other", type=Path)
    cmp_.add_argument("--name", default="mujoco_versions")
    args = parser.parse_args()
    if args.command == "record":
        record(args.tasks.split(","), [int(s) for s in args.seeds.split(",")], args.out)
    else:
        compare(args.reference, args.other, args.name)


if __name__ == "__main__":
    main()
