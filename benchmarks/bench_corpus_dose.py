"""How much human video does retrieval need? Corpus size against retrieval precision, and its cost.

For each size in ``--sizes`` (videos per task, every task the generator knows): generate the corpus
(``arvrm-make-human-corpus``) and convert it (``arvrm-convert-human``, MediaPipe), each timed, then
score retrieval for every frame of the robot data against it (``bench_retrieval_precision.measure``,
J = 2, the robot window at stride 1): the share of the top-J windows from a video of the robot
task (scene precision), ending on the robot task's own action (action precision), and ending on
another action of its scene (other action: closing for door-open). The robot data are the
ladder's tasks (``--tasks``), collected once.

    python benchmarks/bench_corpus_dose.py --work /tmp/dose [--sizes 3,10,30]

Writes ``benchmarks/results/corpus_dose.{md,json}``.
"""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

sys.path.insert(0, str(Path(__file__).parent))
from bench_retrieval_precision import RESULTS, measure  # noqa: E402

LADDER_TASKS = "button-press-topdown-v3,door-open-v3,plate-slide-v3,drawer-close-v3"
# The config's default score, language alone, and the policy's own retrieval (with and without its language margin).
SCORES = ("language + visual mean", "language only", "policy's retrieval")


def main() -> None:
    from lerobot_arvrm.demo import HUMAN_REPO_ID, ROBOT_REPO_ID, collect_robot_dataset
    from lerobot_arvrm.pipeline import bin_path, run

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True, help="where the corpora, datasets and robot data go")
    parser.add_argument("--sizes", default="3,10,30", help="videos per task")
    parser.add_argument("--tasks", default=LADDER_TASKS, help="the robot tasks (Meta-World)")
    parser.add_argument("--episodes", type=int, default=12, help="robot episodes per task")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    t0 = time.perf_counter()
    robot = collect_robot_dataset(args.work.resolve(), args.tasks, args.episodes, 128)
    results = {"command": "python " + " ".join(sys.argv), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, "
               f"{_cpu_name()}", "date": time.strftime("%Y-%m-%d"), "robot_minutes": (time.perf_counter() - t0) / 60,
               "sizes": []}  # fmt: skip
    for size in (int(s) for s in args.sizes.split(",")):
        corpus, human = args.work.resolve() / f"corpus_{size}", args.work.resolve() / f"human_{size}"
        t0 = time.perf_counter()
        run([bin_path("arvrm-make-human-corpus"), "--root", str(corpus), "--variants-per-task", str(size),
             "--workers", str(args.workers), "--no-progress"])  # fmt: skip
        t1 = time.perf_counter()
        run([bin_path("arvrm-convert-human"), "--ego4d-root", str(corpus), "--output", str(human), "--repo-id",
             HUMAN_REPO_ID, "--workers", str(args.workers), "--no-progress"])  # fmt: skip
        t2 = time.perf_counter()
        scored = measure(argparse.Namespace(
            human_root=human, corpus=corpus, human_repo_id=HUMAN_REPO_ID, robot_root=robot, robot_repo_id=ROBOT_REPO_ID,
            strides="1", top=2, phase_weight=1.0,
        ))  # fmt: skip
        info = json.loads((corpus / ".arvrm-corpus" / "info.json").read_text())
        entry = {
            "videos_per_task": size, "videos": info["videos"], "human_windows": scored["human_windows"],
            "windows_showing": scored["windows_showing"], "generate_minutes": (t1 - t0) / 60, "convert_minutes": (t2 - t1) / 60,
            "measure_minutes": (time.perf_counter() - t2) / 60, "chance": scored["chance"], "action_chance": scored["action_chance"],
            "rows": [r for r in scored["rows"] if r["score"].startswith(SCORES)],
        }  # fmt: skip
        results["sizes"].append(entry)
        print(json.dumps({k: v for k, v in entry.items() if k != "rows"}), flush=True)
        write(results)


def _cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def write(results: dict) -> None:
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "corpus_dose.json").write_text(json.dumps(results, indent=2))
    tasks = list(results["sizes"][0]["windows_showing"]) if results["sizes"] else []
    lines = [
        "# Corpus size against retrieval precision",
        "",
        f"Command: `{results['command']}` on {results['machine']} ({results['date']}); robot data "
        f"({results['robot_minutes']:.1f} min to collect): {', '.join(tasks)}, every frame a query. Top-2 windows per "
        "query; scene precision: from a video of the robot task; action precision: ending on the robot task's own action "
        "(the corpus's ground truth); other action: ending on another action of that scene (closing for door-open). "
        "With language alone every window of a text ties, so which of them the top-2 holds is the order of the tie (a "
        "window before the hand sets off counts as no action): its action precision is not retrieval's. The policy's "
        "retrieval is what stage 2 runs (HumanWindowIndex: whole texts until a tenth of the windows, language + visual "
        "mean), with the policy's default language margin and without one. Other action per task: in the order of the "
        "action precision columns.",
        "",
        "| videos per task | human windows | windows on each task's action | generate, min | convert, min | score | "
        "shortlist | scene precision | action precision (chance) | other action | "
        + " | ".join(f"action precision, {t}" for t in tasks) + " | other action per task |",
        "|---:|---:|---|---:|---:|---|---|---:|---:|---:|" + "---:|" * len(tasks) + "---|",
    ]
    for entry in results["sizes"]:
        showing = ", ".join(str(entry["windows_showing"][t]) for t in tasks)
        for row in entry["rows"]:
            lines.append(
                f"| {entry['videos_per_task']} | {entry['human_windows']} | {showing} | {entry['generate_minutes']:.1f} | "
                f"{entry['convert_minutes']:.1f} | {row['score']} | {row['shortlist']} | {row['precision']:.3f} | "
                f"{row['action_precision']:.3f} ({entry['action_chance']:.3f}) | {row['other_action']:.3f} | "
                + " | ".join(f"{row['per_task_action'][t]:.3f}" for t in tasks) + " | "
                + ", ".join(f"{row['per_task_other_action'][t]:.3f}" for t in tasks) + " |"
            )
    (RESULTS / "corpus_dose.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
