"""bf16 frozen encoders (``ARVRMConfig.frozen_encoder_precision``) against fp32, side by side.

1. Encoders: time per call and feature drift (the smallest cosine of a bf16 output row to its fp32
   row: CLS / pooled feature, every patch token, text embeddings) for
   * MAE ViT-B/16 at 224 px with random weights (the paper's encoder; the hub checkpoint is not
     reachable offline, and neither speed nor the rounding error depends much on the values),
     2 frames (one control step of 2 cameras);
   * EfficientNet-Lite0 at 128 px (configs/policy/arvrm_small_cpu.json), 2 and 16 frames;
   * MiniLM (the offline text encoder), 16 instructions.
2. Actions of a trained checkpoint (``--checkpoint``) over episodes of its robot dataset
   (``--robot-root``), replayed through the policy once with fp32 and once with bf16 encoders on
   the same observations: the largest absolute difference of the (unnormalised) actions, and
   the actions' own range for scale.
3. Training steps/s of the small CPU config (robot only, two passes over ``--steps`` batches of
   the same dataset, same initial weights) with the encoders in fp32 or bf16 and the trainable modules in
   fp32 or under bf16 autocast through accelerate's ``mixed_precision="bf16"`` (what
   ``lerobot-train --policy.use_amp=true`` turns on for a CPU), with the loss of every step, to
   compare the curves.

    python benchmarks/bench_bf16_encoders.py --checkpoint outputs/demo/stage2/checkpoints/last/pretrained_model \\
        --robot-root outputs/demo/robot [--episodes 3] [--steps 40] [--repeats 7]

Writes ``benchmarks/results/bf16_encoders.{md,json}``.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_train_throughput import make_policy, robot_batches  # noqa: E402

RESULTS = Path(__file__).parent / "results"
PRECISIONS = ("fp32", "bf16")


def min_cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(F.cosine_similarity(a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1]), dim=-1).min())


def interleaved(fns: dict, repeats: int) -> dict:
    """Median seconds per call of each function, the calls interleaved (shared-load fairness)."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) for name, t in times.items()}


def encoder_rows(repeats: int, workdir: Path) -> list[dict]:
    from transformers import ViTMAEConfig, ViTMAEModel

    from lerobot_arvrm.model.encoders import FrozenImageEncoder, FrozenTextEncoder

    torch.manual_seed(0)
    mae = workdir / "vit_mae_base_random"
    ViTMAEModel(ViTMAEConfig(mask_ratio=0.0)).save_pretrained(mae)
    cases = [
        ("MAE ViT-B/16, 224 px", FrozenImageEncoder(str(mae), 224), 2),
        ("EfficientNet-Lite0, 128 px", FrozenImageEncoder("offline:efficientnet_lite0", 128), 2),
        ("EfficientNet-Lite0, 128 px", FrozenImageEncoder("offline:efficientnet_lite0", 128), 16),
    ]
    rows = []
    for name, encoder, frames in cases:
        images = torch.rand(frames, 3, 200, 200)

        def run(precision, encoder=encoder, images=images):
            encoder.precision = precision
            return encoder(images)

        out = {p: run(p) for p in PRECISIONS}
        seconds = interleaved({p: lambda p=p: run(p) for p in PRECISIONS}, repeats)
        rows.append({
            "encoder": name, "inputs": f"{frames} frames", **{f"{p}_ms": 1e3 * seconds[p] for p in PRECISIONS},
            "min_cos_cls": min_cosine(out["fp32"][0], out["bf16"][0]),
            "min_cos_patches": min_cosine(out["fp32"][1], out["bf16"][1]),
        })  # fmt: skip
        print(rows[-1], flush=True)
    text = FrozenTextEncoder("offline:minilm")
    tasks = [f"pick up the {c} block and put it in drawer {i}" for i, c in enumerate(["red", "blue", "green", "gray"] * 4)]

    def encode(precision):
        text.precision = precision
        return text._encode(tasks)  # the encoder itself, not its per-string cache

    out = {p: encode(p) for p in PRECISIONS}
    seconds = interleaved({p: lambda p=p: encode(p) for p in PRECISIONS}, repeats)
    rows.append({
        "encoder": "MiniLM (text)", "inputs": f"{len(tasks)} texts", **{f"{p}_ms": 1e3 * seconds[p] for p in PRECISIONS},
        "min_cos_cls": min_cosine(out["fp32"], out["bf16"]), "min_cos_patches": None,
    })  # fmt: skip
    print(rows[-1], flush=True)
    return rows


def set_precision(policy, precision: str) -> None:
    policy.image_encoder.precision = policy.text_encoder.precision = precision
    policy.text_encoder._cache.clear()


def action_drift(checkpoint: Path, robot_root: Path, repo_id: str, episodes: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_arvrm import ARVRMPolicy

    policy = ARVRMPolicy.from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    dataset = LeRobotDataset(repo_id, root=robot_root)
    bounds = dataset.meta.episodes["dataset_from_index"], dataset.meta.episodes["dataset_to_index"]
    keys = [*policy.config.image_features, "observation.state"]
    worst, scale, steps = 0.0, 0.0, 0
    for episode in range(min(episodes, dataset.meta.total_episodes)):
        frames = [dataset[i] for i in range(int(bounds[0][episode]), int(bounds[1][episode]))]
        actions = {}
        for precision in PRECISIONS:
            set_precision(policy, precision)
            policy.reset()
            actions[precision] = torch.cat([
                post(policy.select_action(pre({**{k: f[k][None] for k in keys}, "task": [f["task"]]}))) for f in frames
            ])  # fmt: skip
        worst = max(worst, float((actions["bf16"] - actions["fp32"]).abs().max()))
        scale = max(scale, float(actions["fp32"].abs().max()))
        steps += len(frames)
    return {"episodes": min(episodes, dataset.meta.total_episodes), "steps": steps, "max_abs_action_diff": worst,
            "max_abs_action": scale}  # fmt: skip


def training_rows(args) -> list[dict]:
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(args.robot_repo_id, root=args.robot_root)
    rows, batches = [], None
    for encoders in PRECISIONS:
        for trainable in ("fp32", "bf16 autocast"):
            policy = make_policy("none", meta, args)
            set_precision(policy, encoders)
            if batches is None:
                batches = robot_batches(policy, args)
            AcceleratorState._reset_state(reset_partial_state=True)  # one process, several precisions
            accelerator = Accelerator(mixed_precision="bf16" if trainable != "fp32" else "no", cpu=True)
            optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
            torch.manual_seed(0)
            losses, seconds = [], []
            for _ in range(2):  # pass 1 fills the frame-feature cache (encoders run), pass 2 reads it
                start = time.perf_counter()
                for batch in batches:
                    with accelerator.autocast():
                        loss, _ = policy.forward(batch)
                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
                    losses.append(loss.item())
                seconds.append(time.perf_counter() - start)
            rows.append({"encoders": encoders, "trainable": trainable, "losses": losses,
                         "steps_per_s_cold": len(batches) / seconds[0], "steps_per_s_warm": len(batches) / seconds[1]})  # fmt: skip
            print({k: v for k, v in rows[-1].items() if k != "losses"}, flush=True)
    return rows


def markdown(report: dict) -> str:
    lines = [
        "# bf16 frozen encoders vs fp32",
        "",
        f"`{report['command']}`; {report['threads']} threads; load average (1, 5, 15 min) at the start "
        f"{report['load_start']}, at the end {report['load_end']}. Times: medians of {report['args']['repeats']} "
        "interleaved calls after a warm-up.",
        "",
        "| encoder | inputs | fp32 ms | bf16 ms | speed-up | min cosine, CLS / text | min cosine, patches |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in report["encoders"]:
        patches = "" if r["min_cos_patches"] is None else f"{r['min_cos_patches']:.6f}"
        lines.append(
            f"| {r['encoder']} | {r['inputs']} | {r['fp32_ms']:.1f} | {r['bf16_ms']:.1f} | "
            f"{r['fp32_ms'] / r['bf16_ms']:.2f}x | {r['min_cos_cls']:.6f} | {patches} |"
        )
    if report.get("actions"):
        a = report["actions"]
        lines += [
            "",
            f"Actions of `{report['args']['checkpoint']}` over {a['episodes']} episodes ({a['steps']} control steps) of "
            f"its robot dataset, replayed with fp32 and with bf16 encoders: largest absolute difference "
            f"{a['max_abs_action_diff']:.2e} (the actions reach {a['max_abs_action']:.3f}).",
        ]
    if report.get("training"):
        base = report["training"][0]
        lines += [
            "",
            f"## Training, small CPU config, robot only, batch {report['args']['batch_size']}, 2 passes over "
            f"{len(base['losses']) // 2} batches (same initial weights and batches)",
            "",
            "Pass 1 runs the frozen encoders on every frame (cold frame-feature cache), pass 2 reads them from the cache.",
            "",
            "| encoders | trainable modules | steps/s, pass 1 | steps/s, pass 2 | pass 2 vs fp32 / fp32 | largest loss difference to fp32 / fp32 | final loss |",
            "|---|---|---:|---:|---:|---:|---:|",
        ]
        for r in report["training"]:
            diff = max(abs(x - y) for x, y in zip(r["losses"], base["losses"], strict=True))
            lines.append(
                f"| {r['encoders']} | {r['trainable']} | {r['steps_per_s_cold']:.2f} | {r['steps_per_s_warm']:.2f} | "
                f"{r['steps_per_s_warm'] / base['steps_per_s_warm']:.2f}x | {diff:.4f} | {r['losses'][-1]:.4f} |"
            )
        lines += ["", f"First fp32 / fp32 loss {base['losses'][0]:.4f}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, help="a trained checkpoint's pretrained_model directory")
    parser.add_argument("--robot-repo-id", default="local/arvrm_demo")
    parser.add_argument("--robot-root", type=Path, default=Path("outputs/demo/robot"))
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=40, help="training steps per row")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    # make_policy's human-branch fields (unused: robot only).
    args.human_root, args.human_repo_id, args.num_retrieved, args.retrieval_shortlist = "", None, 2, 100
    load_start = [round(x, 2) for x in os.getloadavg()]
    with tempfile.TemporaryDirectory() as workdir:
        report = {"encoders": encoder_rows(args.repeats, Path(workdir))}
    if args.checkpoint:
        report["actions"] = action_drift(args.checkpoint, args.robot_root, args.robot_repo_id, args.episodes)
        print(report["actions"], flush=True)
    if (args.robot_root / "meta" / "info.json").is_file() and args.steps:
        report["training"] = training_rows(args)
    report.update(
        command=" ".join(["python benchmarks/bench_bf16_encoders.py", *sys.argv[1:]]), threads=torch.get_num_threads(),
        load_start=load_start, load_end=[round(x, 2) for x in os.getloadavg()],
        args={k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
    )  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bf16_encoders.json").write_text(json.dumps(report, indent=2) + "\n")
    (RESULTS / "bf16_encoders.md").write_text(markdown(report))
    print(markdown(report))


if __name__ == "__main__":
    main()
