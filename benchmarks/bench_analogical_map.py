"""Does the analogical map m learn? Measurements on trained checkpoints and on a planted problem.

Two parts, each optional:

* ``--stage2 CKPT [--log stage2.log]``: on one batch of the robot dataset with its retrieved
  human windows, through the checkpoint's frozen keypoint head:
  - node spread: ||f_k[i] - mean_i f_k|| / ||mean_i f_k||, averaged over joints and windows
    (how distinct the 21 hand-joint features are);
  - node correlation: the mean |correlation| between two joints' feature variation across
    windows (1 = every joint carries the same information, so no m can tell them apart);
  - gradient spread of L_AR on m across joints: per robot row, std_k(dL/dm[s, k]) / mean_k |dL/dm[s, k]|;
  - m itself: the entropy of each row over the 21 joints (row-normalised |m|; log 21 = 3.04 is
    uniform) and of each column over the 4 components (column-normalised, as the paper's figure;
    log 4 = 1.39 is uniform), and alpha at every logged step of the training log.
* ``--planted``: the test suite's planted problem (``tests/test_analogical_map.py``: targets
  through a known sparse m*, independent joint features, f_s uninformative) over a grid of
  ``new_module_lr_multiplier`` and ``analogy_init_noise``, several seeds: the correlation of the
  learned m with m*, whether each row's largest entry sits on its joint, and L_AR against the
  same run with m frozen.
* ``--planted`` also measures the node spread of a freshly initialised keypoint head of the small
  CPU configuration (d = 128) for several ``node_init_std``, on LayerNorm'ed query outputs.

    .venv/bin/python benchmarks/bench_analogical_map.py --planted \\
        --stage2 outputs/demo/stage2/checkpoints/last/pretrained_model --log outputs/demo/stage2.log

Writes ``benchmarks/results/analogical_map.{md,json}`` (``--label`` names the checkpoint's row).
"""

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

RESULTS = Path(__file__).parent / "results"
TESTS = Path(__file__).parents[1] / "tests"


def entropy(p: torch.Tensor, dim: int) -> torch.Tensor:
    return -(p * p.clamp(min=1e-12).log()).sum(dim)


def checkpoint_stats(path: Path, log: Path | None, batch_size: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_arvrm import ARVRMPolicy
    from lerobot_arvrm.model import losses
    from lerobot_arvrm.pipeline import parse_train_log

    policy = ARVRMPolicy.from_pretrained(path).train()
    cfg = policy.config
    train_cfg = json.loads((path / "train_config.json").read_text())
    robot = LeRobotDataset(train_cfg["dataset"]["repo_id"], root=train_cfg["dataset"]["root"])
    deltas = [i / robot.meta.fps for i in cfg.observation_delta_indices]
    keys = [*cfg.image_features, "observation.state", "action"]
    robot = LeRobotDataset(robot.repo_id, root=robot.root, delta_timestamps={k: deltas for k in keys})
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(path))
    loader = torch.utils.data.DataLoader(robot, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(0))
    batch = pre(next(iter(loader)))

    lang, state, cls, patches, step_valid = policy._robot_inputs(batch, augment=False)
    human = policy._human_windows(batch, lang, cls[:, :, 0], step_valid)
    pred = policy.model(lang, state, cls, patches, step_valid, human)
    _, nodes = policy.model.predict_keypoints(policy.model.human_window(human))  # (B, J, T, K, d)
    valid = human.step_valid.flatten()
    nodes = nodes.detach().flatten(0, 2)[valid]  # (N, K, d)
    mean = nodes.mean(1, keepdim=True)
    spread = ((nodes - mean).norm(dim=-1) / mean.norm(dim=-1).clamp(min=1e-12)).mean().item()
    variation = (nodes - nodes.mean(0)).permute(1, 0, 2).reshape(nodes.shape[1], -1)  # (K, N * d)
    corr = torch.corrcoef(variation).abs()
    k = corr.shape[0]
    node_corr = ((corr.sum() - k) / (k * (k - 1))).item()

    target = batch["action"]
    weight = step_valid & ~batch.get("action_is_pad", torch.zeros_like(step_valid))
    l_ar = losses.analogical_loss(pred.ar_actions, target, weight, human.step_valid)
    (grad,) = torch.autograd.grad(l_ar, policy.model.analogy.m)
    grad_spread = (grad.std(1) / grad.abs().mean(1).clamp(min=1e-30)).tolist()

    m = policy.model.analogy.m.detach().abs()
    rows, columns = m / m.sum(1, keepdim=True), m / m.sum(0, keepdim=True)
    alpha = [(r["step"], r["alpha"]) for r in parse_train_log(log)] if log else []
    return {
        "checkpoint": str(path),
        "windows": int(valid.sum()),
        "node_spread": spread,
        "node_correlation": node_corr,
        "grad_spread_per_row": grad_spread,
        "row_entropy": entropy(rows, 1).tolist(),
        "column_entropy_mean": entropy(columns, 0).mean().item(),
        "row_argmax": m.argmax(1).tolist(),
        "alpha_final": policy.model.analogy.alpha.item(),
        "alpha_log": alpha,
    }


def planted_grid(seeds: int, steps: int) -> list[dict]:
    sys.path.insert(0, str(TESTS))
    from conftest import small_config
    from synthetic import make_human_dataset
    from test_analogical_map import JOINT_OF, S, K, planted_map_run
    from transformers import ViTMAEConfig, ViTMAEModel

    from lerobot_arvrm import ARVRMPolicy

    tiny = tempfile.mkdtemp()
    human_root = Path(tempfile.mkdtemp()) / "human"  # a stage-2 run needs its human dataset to exist
    make_human_dataset(human_root, episodes=2, frames=4)
    torch.manual_seed(0)
    vit = ViTMAEConfig(image_size=32, patch_size=8, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                       intermediate_size=64, mask_ratio=0.0)  # fmt: skip
    ViTMAEModel(vit).save_pretrained(tiny)
    m_star = torch.zeros(S, K)
    m_star[torch.arange(S), torch.tensor(JOINT_OF)] = 1.0
    rows = []
    for multiplier in (1.0, 3.0, 10.0, 30.0):
        for noise in (0.0, 0.1, 0.5):
            cell = {"new_module_lr_multiplier": multiplier, "analogy_init_noise": noise, "corr": [], "rows_right": [], "l_ar": [], "l_ar_fixed_m": []}
            for seed in range(seeds):
                fields = dict(human_branch="ar", human_root=str(human_root), allow_untrained_keypoint_modules=True, optimizer_lr=3e-4,
                              new_module_lr_multiplier=multiplier, analogy_init_noise=noise)  # fmt: skip
                torch.manual_seed(seed)
                m, l_ar = planted_map_run(ARVRMPolicy(small_config(tiny, **fields)), steps, seed=seed)
                torch.manual_seed(seed)
                _, l_fixed = planted_map_run(ARVRMPolicy(small_config(tiny, **fields)), steps, train_m=False, seed=seed)
                cell["corr"].append(torch.corrcoef(torch.stack([m.flatten(), m_star.flatten()]))[0, 1].item())
                cell["rows_right"].append(int((m.argmax(1) == torch.tensor(JOINT_OF)).sum()))
                cell["l_ar"].append(l_ar)
                cell["l_ar_fixed_m"].append(l_fixed)
            rows.append(cell)
            print(f"multiplier {multiplier:g} noise {noise:g}: corr {cell['corr']} rows {cell['rows_right']} l_ar {cell['l_ar']}", flush=True)
    return rows


def node_spread_at_init() -> dict[str, float]:
    from lerobot_arvrm.model.heads import KeypointHead

    spreads = {}
    for std in (0.02, 0.1, 0.3, 1.0):
        torch.manual_seed(0)
        head = KeypointHead(128, 21, node_init_std=std)
        z = torch.nn.functional.layer_norm(torch.randn(256, 128), (128,))
        _, nodes = head.keypoints(z)
        mean = nodes.mean(-2, keepdim=True)
        spreads[str(std)] = ((nodes - mean).norm(dim=-1) / mean.norm(dim=-1)).mean().item()
    return spreads


def write(results: dict) -> None:
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "analogical_map.json").write_text(json.dumps(results, indent=2))
    lines = ["# Does the analogical map learn?", "", "Command: `" + results["command"] + "`", ""]
    if results.get("checkpoints"):
        lines += [
            "## Trained checkpoints (one robot batch and its retrieved windows)",
            "",
            f"Uniform m: row entropy log 21 = {math.log(21):.2f}, column entropy log 4 = {math.log(4):.2f}.",
            "",
            "| checkpoint | node spread | node correlation | grad spread across joints (rows 0-3) | row entropy (rows 0-3) | column entropy | row argmax | alpha start -> end |",
            "|---|---:|---:|---|---|---:|---|---|",
        ]
        for label, r in results["checkpoints"].items():
            alpha = r["alpha_log"]
            alpha_text = f"{alpha[0][1]:.3f} -> {r['alpha_final']:.3f}" if alpha else f"{r['alpha_final']:.3f}"
            lines.append(
                f"| {label} | {r['node_spread']:.3f} | {r['node_correlation']:.3f} | "
                + ", ".join(f"{g:.3f}" for g in r["grad_spread_per_row"]) + " | "
                + ", ".join(f"{e:.3f}" for e in r["row_entropy"]) + f" | {r['column_entropy_mean']:.3f} | "
                f"{r['row_argmax']} | {alpha_text} |"
            )
        lines.append("")
    if results.get("planted"):
        lines += [
            f"## Planted map ({results['planted_steps']} steps, {results['planted_seeds']} seeds, lr 3e-4)",
            "",
            "| lr multiplier | init noise | corr(m, m*) mean (min) | rows on their joint (of 4, per seed) | L_AR | L_AR, m frozen |",
            "|---:|---:|---|---|---:|---:|",
        ]
        for c in results["planted"]:
            mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
            lines.append(
                f"| {c['new_module_lr_multiplier']:g} | {c['analogy_init_noise']:g} | {mean(c['corr']):.3f} ({min(c['corr']):.3f}) | "
                f"{c['rows_right']} | {mean(c['l_ar']):.3f} | {mean(c['l_ar_fixed_m']):.3f} |"
            )
        lines.append("")
    if results.get("node_spread_at_init"):
        lines += ["## Node spread of a new keypoint head (d = 128) by node_init_std", "", "| node_init_std | node spread |", "|---:|---:|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in results["node_spread_at_init"].items()]
        lines.append("")
    (RESULTS / "analogical_map.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stage2", type=Path, help="a stage-2 pretrained_model directory (human_branch ar)")
    parser.add_argument("--log", type=Path, help="its lerobot-train log, for alpha over training")
    parser.add_argument("--label", default="stage 2", help="the checkpoint's row in the table")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--planted", action="store_true", help="run the planted-map grid")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=150)
    args = parser.parse_args()
    previous = json.loads((RESULTS / "analogical_map.json").read_text()) if (RESULTS / "analogical_map.json").is_file() else {}
    results = {"command": "python " + " ".join(sys.argv), "checkpoints": previous.get("checkpoints", {})}
    if args.stage2:
        results["checkpoints"][args.label] = checkpoint_stats(args.stage2, args.log, args.batch_size)
        print(json.dumps(results["checkpoints"][args.label], indent=1)[:2000])
    if args.planted:
        results.update(planted=planted_grid(args.seeds, args.steps), planted_steps=args.steps, planted_seeds=args.seeds,
                       node_spread_at_init=node_spread_at_init())  # fmt: skip
    elif "planted" in previous:
        results.update({k: previous[k] for k in ("planted", "planted_steps", "planted_seeds", "node_spread_at_init") if k in previous})
    write(results)


if __name__ == "__main__":
    main()
