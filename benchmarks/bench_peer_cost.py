"""What a model step in training and an action in a rollout cost for LeRobot's ACT and Diffusion
Policy at sizes chosen for these demonstrations, beside arvrm's small CPU config, in one run.

It sizes the peer screen (``configs/experiment/peer_screen.json``): LeRobot's defaults are built
for 50 Hz ALOHA demonstrations of hundreds of frames and a GPU (ACT: a chunk of 100 actions, a
512-wide transformer; Diffusion: a 64-step horizon and a 250M-parameter U-Net denoised 100 times
per chunk), while the Meta-World demonstrations here have about 80 frames and a 2-core CPU.

Each variant's policy, processors and batches are built as ``lerobot-train`` builds them
(``make_policy_config``, ``make_policy`` with the dataset's metadata, ``make_pre_post_processors``
with its stats, the dataset with the policy's delta timestamps, the policy's optimizer preset),
with no pretrained backbone (there is no ImageNet download offline). Per variant:

* **model step**: forward + backward + optimizer step at the batch size on batches loaded
  beforehand (no data loading, gradient clipping or LR scheduler), median of ``--steps`` steps
  after ``--warmup``, on the same robot frames for every variant;
* **rollout, per action**: ``select_action`` on one observation after ``reset``, over whole
  chunks (at least ``--acts`` calls, a multiple of ``n_action_steps``): a chunking policy pays its
  chunk once per ``n_action_steps`` actions, and this is that cost spread over them;
* parameters, all and those of the vision encoder (ResNet-18 for the peers, trained; arvrm's
  EfficientNet-Lite0 is frozen).

Variants round-robin, one timed step each in turn, so the machine's load falls on all of them
alike. ``--variant NAME=TYPE:key=value;key=value`` adds one (values are JSON; lists become tuples).

    .venv/bin/python benchmarks/bench_peer_cost.py --robot-root outputs/demo/robot

Writes ``benchmarks/results/peer_cost.{md,json}``.
"""

import argparse
import json
import math
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from provenance import cpu_name  # noqa: E402

RESULTS = Path(__file__).parent / "results"

DEFAULT_VARIANTS = [
    "arvrm small CPU (reference)=arvrm:",
    "ACT, LeRobot's defaults=act:",
    "ACT, chunk 20, 256 wide=act:chunk_size=20;n_action_steps=20;dim_model=256;dim_feedforward=1024",
    "ACT, chunk 10, 256 wide=act:chunk_size=10;n_action_steps=10;dim_model=256;dim_feedforward=1024",
    "ACT, chunk 50, 256 wide=act:chunk_size=50;n_action_steps=50;dim_model=256;dim_feedforward=1024",
    "ACT, chunk 20, 512 wide=act:chunk_size=20;n_action_steps=20",
    "Diffusion, LeRobot's defaults=diffusion:",
    *[f"Diffusion, {name}, DDIM 10=diffusion:{fields};use_group_norm=true;crop_shape=[116,116];"
      'noise_scheduler_type="DDIM";num_inference_steps=10'
      for name, fields in [
          ("horizon 16, U-Net 64-128-256", "horizon=16;n_action_steps=8;drop_n_last_frames=7;down_dims=[64,128,256]"),
          ("horizon 16, U-Net 128-256-512", "horizon=16;n_action_steps=8;drop_n_last_frames=7;down_dims=[128,256,512]"),
          ("horizon 32, U-Net 64-128-256", "horizon=32;n_action_steps=16;drop_n_last_frames=15;down_dims=[64,128,256]"),
      ]],
]
VISION = ("backbone", "rgb_encoder", "image_encoder")


def parse_variant(spec: str) -> tuple[str, str, dict]:
    """``NAME=TYPE:key=value;...`` -> (name, policy type, config fields)."""
    name, _, rest = spec.partition("=")
    policy_type, _, fields_text = rest.partition(":")
    if not name or not policy_type:
        raise SystemExit(f"--variant {spec!r}: expected NAME=TYPE:key=value;key=value")
    fields = {}
    for item in filter(None, fields_text.split(";")):
        key, _, value = item.partition("=")
        parsed = json.loads(value)
        fields[key] = tuple(parsed) if isinstance(parsed, list) else parsed
    return name, policy_type, fields


def build(policy_type: str, fields: dict, meta):
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    from lerobot_arvrm.pipeline import SMALL_CPU_CONFIG  # importing the package registers the arvrm policy type

    if policy_type == "arvrm":
        base = json.loads(SMALL_CPU_CONFIG.read_text())["policy"]
        base.pop("type")
        fields = {**base, "human_branch": "none", **fields}
    else:
        fields = {"pretrained_backbone_weights": None, **fields}
    fields = {"device": "cpu", "push_to_hub": False, **fields}
    config = make_policy_config(policy_type, **fields)
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=meta)
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    return policy, preprocessor


def batches_for(policy, preprocessor, meta, args) -> list[dict]:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(args.robot_repo_id, root=args.robot_root,
                             delta_timestamps=resolve_delta_timestamps(policy.config, meta))  # fmt: skip
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))  # fmt: skip
    wanted = args.warmup + args.steps
    batches = []
    for batch in loader:
        batches.append(preprocessor(batch))
        if len(batches) == wanted:
            return batches
    raise SystemExit(f"{args.robot_root} gives only {len(batches)} batches of {args.batch_size}; lower --steps")


def observation_for(policy, preprocessor, args) -> dict:
    """One frame as ``lerobot-eval`` hands it to the policy: a batch of one, no time axis."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frame = LeRobotDataset(args.robot_repo_id, root=args.robot_root)[0]
    keys = [*policy.config.image_features, "observation.state"]
    batch = {key: frame[key][None] for key in keys}
    batch["task"] = [frame["task"]]
    return preprocessor(batch)


class Variant:
    def __init__(self, spec: str, meta, args):
        self.name, self.policy_type, self.fields = parse_variant(spec)
        self.policy, preprocessor = build(self.policy_type, self.fields, meta)
        self.policy.train()
        self.optimizer = self.policy.config.get_optimizer_preset().build(self.policy.get_optim_params())
        self.batches = batches_for(self.policy, preprocessor, meta, args)
        self.observation = observation_for(self.policy, preprocessor, args)
        self.step_seconds: list[float] = []
        self.act_seconds: list[float] = []

    def train_step(self, i: int) -> float:
        start = time.perf_counter()
        loss, _ = self.policy.forward(self.batches[i])
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return time.perf_counter() - start

    def rollout_seconds(self, acts: int) -> float:
        """Seconds per action over whole chunks of at least ``acts`` actions."""
        chunk = getattr(self.policy.config, "n_action_steps", 1) or 1
        acts = math.ceil(acts / chunk) * chunk
        self.policy.eval()
        self.policy.reset()
        with torch.no_grad():
            start = time.perf_counter()
            for _ in range(acts):
                self.policy.select_action(dict(self.observation))
            seconds = (time.perf_counter() - start) / acts
        self.policy.train()
        return seconds

    def row(self) -> dict:
        config = self.policy.config
        return {
            "name": self.name, "type": self.policy_type, "fields": {k: list(v) if isinstance(v, tuple) else v for k, v in self.fields.items()},
            "train_step_s": statistics.median(self.step_seconds), "train_step_s_all": self.step_seconds,
            "rollout_step_ms": 1e3 * min(self.act_seconds), "rollout_step_ms_all": [1e3 * s for s in self.act_seconds],
            "parameters": sum(p.numel() for p in self.policy.parameters()),
            "trainable_parameters": sum(p.numel() for p in self.policy.parameters() if p.requires_grad),
            "vision_parameters": sum(p.numel() for n, p in self.policy.named_parameters() if any(v in n for v in VISION)),
            "n_action_steps": getattr(config, "n_action_steps", None),
        }  # fmt: skip


def write(rows: list[dict], args, argv: list[str]) -> None:
    command = shlex.join(["python", "benchmarks/bench_peer_cost.py", *argv])
    load = os.getloadavg()
    meta = {"command": command, "cpu": cpu_name(), "machine": platform.machine(), "threads": torch.get_num_threads(),
            "batch_size": args.batch_size, "steps": args.steps, "warmup": args.warmup, "acts": args.acts,
            "load_average_1_5_15": list(load), "robot_root": str(args.robot_root)}  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "peer_cost.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    reference = rows[0]["train_step_s"]
    lines = [
        "# What a model step and a rollout action cost: LeRobot's ACT and Diffusion Policy beside arvrm",
        "",
        f"`{command}`",
        "",
        f"{meta['cpu']}, {meta['threads']} threads, batch {args.batch_size}; model step (forward, backward, optimizer; "
        f"batches loaded beforehand): median of {args.steps} steps after {args.warmup} warm-up steps, variants taken in "
        f"turn; rollout: `select_action` on one observation, ms per action over whole chunks (at least {args.acts} "
        f"calls), fastest of {len(rows[0]['rollout_step_ms_all'])}. "
        f"Load average at the end: {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min) on "
        f"{os.cpu_count()} cores.",
        "",
        "| variant | parameters (trainable; vision encoder) | model step, s | vs arvrm | 800 steps, min | rollout, ms per action |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['parameters'] / 1e6:.1f}M ({r['trainable_parameters'] / 1e6:.1f}M; {r['vision_parameters'] / 1e6:.1f}M) | "
            f"{r['train_step_s']:.3f} | {r['train_step_s'] / reference:.1f}x | {800 * r['train_step_s'] / 60:.1f} | "
            f"{r['rollout_step_ms']:.1f} |"
        )
    lines += ["", "Fields of each variant (beside `pretrained_backbone_weights=null` for the peers):", ""]
    lines += [f"- {r['name']}: `{json.dumps(r['fields'])}`" for r in rows]
    (out / "peer_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robot-root", type=Path, required=True)
    parser.add_argument("--robot-repo-id", default="local/arvrm_demo_robot")
    parser.add_argument("--variant", action="append", help="NAME=TYPE:key=value;... (default: the built-in set)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5, help="timed training steps per variant")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--acts", type=int, default=16, help="select_action calls per rollout timing")
    parser.add_argument("--repeats", type=int, default=2, help="rollout timings per variant (the fastest counts)")
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(args.robot_repo_id, root=args.robot_root)
    variants = []
    for spec in args.variant or DEFAULT_VARIANTS:
        variants.append(Variant(spec, meta, args))
        print(f"built {variants[-1].name}", flush=True)
    for i in range(args.warmup):
        for v in variants:
            v.train_step(i)
    for i in range(args.warmup, args.warmup + args.steps):
        for v in variants:
            v.step_seconds.append(v.train_step(i))
        print(f"timed step {i - args.warmup + 1}/{args.steps}", flush=True)
    for _ in range(args.repeats):
        for v in variants:
            v.act_seconds.append(v.rollout_seconds(args.acts))
    write([v.row() for v in variants], args, argv)


if __name__ == "__main__":
    main()
