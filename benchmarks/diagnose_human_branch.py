"""Where does stage 2's human branch act? Diagnostics on the checkpoints of an experiment table.

For the row-seeds of an ``arvrm-experiment`` config whose checkpoints are still under its ``--out``
(each found by the weights digest its cells record, so the diagnostics describe the table's own
trainings):

1. **Retrieval against the robot's progress.** For every training frame of the robot data, the
   top-J windows the AR rows retrieve: the task and action the corpus's ground truth says each
   window ends on, and how far through that action (0: the hand sets off, 1: it lets go), against
   the robot sample's progress through its episode (frame / last frame). A scatter plot, and per
   quarter of robot progress the share of windows on the task's own action and their mean progress.
2. **Gradients.** On 20 training batches, each row's L_state and L_AR gradients at its final
   weights: their norms per module group (shared, state head and robot encoders, analogical map)
   and their cosine on the shared modules. L_AR's gradient is the full loss's at beta = 1 minus
   L_state's, with the same robot dropout masks (the human windows' masks do not enter L_state).
3. **Drift.** How far each row's shared modules moved from the stage-1 checkpoint
   (||w - w_stage1|| / ||w_stage1|| per module).
4. **Inference heads** (``--eval-episodes`` > 0): the AR checkpoints evaluated with
   ``inference_head`` state, ar and mean on the config's evaluated tasks.

    python benchmarks/diagnose_human_branch.py --config_path=configs/experiment/screen_human_branch.json \\
        [--rows "full AR-VRM,pretraining only"] [--eval-episodes 25] [--out=... --results=... --seeds=[...]]

Run it with the code that trained the checkpoints (a checkpoint's config.json holds the fields of
its time; a field added since would take its new default here).

Writes ``benchmarks/results/<--name>.{md,json}`` and ``<--name>_retrieval.png`` (default name
``human_branch_diagnostics``).
"""

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def checkpoints(cfg, rows: list[str]) -> dict[tuple[str, int], Path]:
    """(row, seed) -> the checkpoint its cells were evaluated from, for the row-seeds still under ``cfg.out``."""
    from lerobot_arvrm.experiment import Trained, cell_path, row_dir

    found = {}
    for row in (r for r in cfg.rows if r.name in rows):
        for seed in cfg.seeds:
            cell = cell_path(cfg.results, row.name, seed, cfg.eval_task_list()[0])
            if not cell.is_file():
                continue
            digest = json.loads(cell.read_text())["checkpoint"]
            for candidate in sorted((cfg.out / "train").glob(f"{row_dir(row.name)}_seed{seed}-*/checkpoints/last/pretrained_model")):
                if Trained.of(candidate).digest == digest:
                    found[row.name, seed] = candidate
    return found


def load_policy(checkpoint: Path, robot_root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_arvrm import ARVRMPolicy
    from lerobot_arvrm.demo import ROBOT_REPO_ID

    # the robot data's metadata: an oracle-retrieval row places its samples with it
    policy = ARVRMPolicy.from_pretrained(checkpoint, dataset_meta=LeRobotDatasetMetadata(ROBOT_REPO_ID, root=robot_root))
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    return policy, pre


def robot_batches(policy, robot_root: Path, episodes: list[int], batch_size: int, limit: int | None):
    """Training windows of the robot data (the policy's delta timestamps), in order, raw (not preprocessed)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from lerobot_arvrm.demo import ROBOT_REPO_ID

    meta = LeRobotDatasetMetadata(ROBOT_REPO_ID, root=robot_root)
    dataset = LeRobotDataset(ROBOT_REPO_ID, root=robot_root, episodes=episodes,
                             delta_timestamps=resolve_delta_timestamps(policy.config, meta))  # fmt: skip
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=limit is not None,
                                         generator=torch.Generator().manual_seed(0))  # fmt: skip
    for i, batch in enumerate(loader):
        if limit is not None and i >= limit:
            return
        yield batch, meta


def retrieval_against_progress(policy, pre, robot_root: Path, episodes: list[int], corpus: Path) -> dict:
    from lerobot_arvrm.envs.paraphrases import task_of_instruction
    from lerobot_arvrm.retrieval.oracle import OracleRetrieval

    source = policy.human_source()
    human_root = Path(policy.config.human_root)
    truth = OracleRetrieval(source.store, human_root, corpus, np.ones(len(source.store.episode), dtype=bool))
    points = []  # (robot progress, human progress or nan, same action, other action of the scene)
    policy.eval()
    for raw, meta in robot_batches(policy, robot_root, episodes, 32, None):
        windows = policy.retrieve_human_windows(pre(raw))
        starts = {int(e): int(meta.episodes["dataset_from_index"][int(e)]) for e in raw["episode_index"]}
        lengths = {int(e): int(meta.episodes["length"][int(e)]) for e in raw["episode_index"]}
        for b in range(len(raw["task"])):
            episode = int(raw["episode_index"][b])
            robot_progress = (int(raw["index"][b]) - starts[episode]) / max(lengths[episode] - 1, 1)
            task = task_of_instruction(raw["task"][b]).removesuffix("-v3")
            for frame in windows.frame_index[b].tolist():
                performs = truth.performs[frame]
                points.append((task, robot_progress, float(truth.progress[frame]), performs == task, performs))
    return {"points": points}  # (robot task, robot progress, window's progress, on the task's action, its action)


def summarize_retrieval(points: list) -> list[dict]:
    """Per (row, robot task, quarter of robot progress), over the row's seeds: ``points`` are
    (row, robot task, robot progress, window's progress, on the task's action, its action)."""
    rows = []
    for row, task in sorted({p[:2] for p in points}):
        mine = [p[2:] for p in points if p[:2] == (row, task)]
        for low in (0.0, 0.25, 0.5, 0.75):
            quarter = [p for p in mine if low <= p[0] < low + 0.25 or (low == 0.75 and p[0] == 1.0)]
            same = [p for p in quarter if p[2]]
            rows.append({
                "row": row, "task": task, "robot_progress": f"{low:.2f}-{low + 0.25:.2f}", "windows": len(quarter),
                "own_action": len(same) / max(len(quarter), 1),
                "no_action": sum(p[3] == "" for p in quarter) / max(len(quarter), 1),
                "mean_human_progress_own_action": float(np.mean([p[1] for p in same])) if same else None,
            })  # fmt: skip
    return rows


def plot_retrieval(points: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({p[:2] for p in points})  # (row, robot task)
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.6), squeeze=False)
    for ax, (row, task) in zip(axes[0], panels, strict=True):
        mine = [p[2:] for p in points if p[:2] == (row, task)]
        for same, colour, label in ((True, "tab:green", "its own action"), (False, "tab:red", "another action")):
            xs = [p[0] for p in mine if p[2] == same and not np.isnan(p[1])]
            ys = [p[1] for p in mine if p[2] == same and not np.isnan(p[1])]
            ax.scatter(xs, ys, s=4, alpha=0.3, c=colour, label=label)
        ax.plot([0, 1], [0, 1], "k--", lw=0.8)
        ax.set(title=f"{row}: {task}", xlabel="robot progress through its episode",
               ylabel="retrieved window: progress through its action")  # fmt: skip
    axes[0][0].legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def gradients(policy, pre, robot_root: Path, episodes: list[int], batches: int) -> dict:
    """Norms of L_state's and L_AR's gradients per group, and their cosine on the shared modules.

    L_AR's gradient is the full loss's at beta = 1 minus L_state's (beta = 0), with the same robot
    dropout masks; the rows' own beta does not enter (a beta-0 row has an L_AR all the same)."""
    beta = policy.config.ar_loss_weight
    policy.train()
    named = [(n, p) for n, p in policy.model.named_parameters() if p.requires_grad]
    labels = {"shared": "shared", "keypoint": "keypoint modules", "robot": "state head and robot encoders"}

    def group(name: str) -> str:
        return "analogical map" if name.startswith("analogy.") else labels[policy.model.parameter_group(name)]

    def grads_of(batch, weight: float, seed: int) -> torch.Tensor:
        policy.config.ar_loss_weight = weight
        torch.manual_seed(seed)  # the same robot dropout masks for both losses
        policy.zero_grad()
        policy.forward(batch)[0].backward()
        return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten() for _, p in named])

    sizes = [p.numel() for _, p in named]
    groups = np.repeat([group(n) for n, _ in named], sizes)
    out = {g: {"l_state": [], "l_ar": []} for g in dict.fromkeys(groups)}
    cosines = []
    for i, (raw, _) in enumerate(robot_batches(policy, robot_root, episodes, 8, batches)):
        batch = pre(raw)
        g_state = grads_of(batch, 0.0, i)
        g_ar = grads_of(batch, 1.0, i) - g_state
        for g in out:
            mask = torch.from_numpy(groups == g)
            out[g]["l_state"].append(g_state[mask].norm().item())
            out[g]["l_ar"].append(g_ar[mask].norm().item())
        shared = torch.from_numpy(groups == "shared")
        cosines.append(torch.nn.functional.cosine_similarity(g_state[shared], g_ar[shared], dim=0).item())
    policy.config.ar_loss_weight = beta
    return {"norms": {g: {k: float(np.mean(v)) for k, v in d.items()} for g, d in out.items()},
            "shared_cosine": [float(np.mean(cosines)), float(np.min(cosines)), float(np.max(cosines))]}  # fmt: skip


def drift(checkpoint: Path, stage1: Path) -> dict:
    from lerobot_arvrm.checkpoint import load_safetensors
    from lerobot_arvrm.model.arvrm import SHARED_PREFIXES

    now = {k.removeprefix("model."): v for k, v in load_safetensors(checkpoint / "model.safetensors").items()}
    start = {k.removeprefix("model."): v for k, v in load_safetensors(stage1 / "model.safetensors").items()}
    result = {}
    for prefix in SHARED_PREFIXES:
        keys = [k for k in now if k.startswith(prefix) and k in start and now[k].is_floating_point()]
        if keys:
            diff = torch.sqrt(sum(((now[k] - start[k]).float() ** 2).sum() for k in keys))
            norm = torch.sqrt(sum((start[k].float() ** 2).sum() for k in keys))
            result[prefix.rstrip(".")] = (diff / norm).item()
    return result


def main() -> None:
    import draccus

    from lerobot_arvrm.demo import human_corpus_root
    from lerobot_arvrm.experiment import ExperimentConfig, _robot_data, split_episodes
    from lerobot_arvrm.pipeline import evaluate

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config_path", required=True, help="the experiment's config (its --out holds the checkpoints)")
    parser.add_argument("--rows", default="full AR-VRM,pretraining only", help="rows to diagnose (comma list)")
    parser.add_argument("--batches", type=int, default=20, help="training batches for the gradients")
    parser.add_argument("--eval-episodes", type=int, default=0, help="episodes per task for the inference heads (0: skip)")
    parser.add_argument("--name", default="human_branch_diagnostics", help="the report's file names under benchmarks/results/")
    args, overrides = parser.parse_known_args()
    # Other arguments are the experiment's own fields, as arvrm-experiment took them (--out, --results, --seeds).
    cfg = draccus.parse(ExperimentConfig, args=[f"--config_path={args.config_path}", *overrides])
    found = checkpoints(cfg, [r.strip() for r in args.rows.split(",")])
    if not found:
        raise SystemExit(f"no checkpoint of the rows {args.rows!r} under {cfg.out / 'train'} matches the cells under {cfg.results}")
    robot, by_task = _robot_data(cfg)
    train_eps, _ = split_episodes(by_task, cfg.demos, cfg.heldout)
    corpus = human_corpus_root(cfg.out.resolve())
    results = {"command": "python " + " ".join(sys.argv), "row_seeds": {f"{r}/seed{s}": str(p) for (r, s), p in found.items()},
               "retrieval": None, "gradients": {}, "drift": {}, "inference_heads": {}}  # fmt: skip
    points = []
    for (row, seed), checkpoint in found.items():
        policy, pre = load_policy(checkpoint, robot)
        key = f"{row}/seed{seed}"
        if policy.config.stage1_checkpoint:
            results["drift"][key] = drift(checkpoint, Path(policy.config.stage1_checkpoint))
        if policy.config.human_branch != "ar":
            continue
        points += [(row, *p) for p in retrieval_against_progress(policy, pre, robot, train_eps, corpus)["points"]]
        results["gradients"][key] = gradients(policy, pre, robot, train_eps, args.batches)
        print(key, results["gradients"][key], flush=True)
        for head in ("state", "ar", "mean") if args.eval_episodes else ():
            info = evaluate(checkpoint, cfg.out.resolve() / "eval_heads" / f"{key.replace('/', '_')}_{head}", ",".join(cfg.eval_task_list()),
                            args.eval_episodes, seed=cfg.eval_seed, policy_flags=(f"--policy.inference_head={head}",))  # fmt: skip
            results["inference_heads"].setdefault(key, {})[head] = {
                e["task_group"]: float(np.mean(e["metrics"]["successes"])) for e in info["per_task"]
            }
    results["retrieval"] = summarize_retrieval(points)
    RESULTS.mkdir(exist_ok=True)
    if points:
        plot_retrieval(points, RESULTS / f"{args.name}_retrieval.png")
    (RESULTS / f"{args.name}.json").write_text(json.dumps(results, indent=1))
    (RESULTS / f"{args.name}.md").write_text(markdown(results, args.name))


def markdown(results: dict, name: str) -> str:
    lines = ["# Diagnostics of the human branch", "", f"Command: `{results['command']}`", "",
             "## Retrieval against the robot's progress", "",
             "| row | task | robot progress | windows | on the task's own action | between actions | their mean progress |",
             "|---|---|---|---:|---:|---:|---:|"]  # fmt: skip
    for r in results["retrieval"] or []:
        mean = r["mean_human_progress_own_action"]
        lines.append(f"| {r['row']} | {r['task']} | {r['robot_progress']} | {r['windows']} | {r['own_action']:.2f} | {r['no_action']:.2f} | "
                     f"{'-' if mean is None else f'{mean:.2f}'} |")  # fmt: skip
    lines += ["", f"![retrieval]({name}_retrieval.png)", "", "## Gradients at the final weights (mean norm over the batches)", "",
              "| row-seed | group | L_state | L_AR |", "|---|---|---:|---:|"]  # fmt: skip
    for key, g in results["gradients"].items():
        for group, norms in g["norms"].items():
            lines.append(f"| {key} | {group} | {norms['l_state']:.3g} | {norms['l_ar']:.3g} |")
        mean, low, high = g["shared_cosine"]
        lines.append(f"| {key} | cosine(L_state, L_AR) on the shared modules | {mean:+.3f} (range {low:+.3f} .. {high:+.3f}) | |")
    lines += ["", "## Drift of the shared modules from the stage-1 checkpoint (relative L2)", ""]
    modules = sorted({m for d in results["drift"].values() for m in d})
    lines += ["| row-seed | " + " | ".join(modules) + " |", "|---|" + "---:|" * len(modules)]
    lines += [f"| {key} | " + " | ".join(f"{d.get(m, float('nan')):.4f}" for m in modules) + " |" for key, d in results["drift"].items()]
    if results["inference_heads"]:
        lines += ["", "## Inference heads (success rate per task)", "", "| row-seed | head | per task |", "|---|---|---|"]
        for key, heads in results["inference_heads"].items():
            for head, per_task in heads.items():
                lines.append(f"| {key} | {head} | " + ", ".join(f"{t} {v:.2f}" for t, v in per_task.items()) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
