"""Per-control-step latency and memory of ARVRM inference: cached history vs re-encoding every frame.

For each configuration and history length h = 1..H, one control step is timed with
  * cached:    ``policy.select_action`` (encodes only the new frames; past steps' tokens are kept),
  * re-encode: ``policy.predict_window`` over the same h steps (what GR-1's reference does each step:
               all h frames of every camera through the frozen encoder again).
Peak memory is the resident-set growth above the loaded model while the steps run (sampled by a
psutil thread every millisecond), per variant, each in its own subprocess.

Configurations:
  paper: GR-1/AR-VRM sizes: d=384, 12 layers, 2 cameras (static + gripper), MAE ViT-B/16 at 224.
         The MAE architecture is built with random weights (the hub checkpoint is not reachable
         offline); latency and memory do not depend on the weight values. The text encoder is the
         wheel-shipped MiniLM: text is encoded once per instruction and cached, so it is not on the
         per-step path in either variant.
  demo:  configs/policy/arvrm_small_cpu.json (EfficientNet-Lite0 at 128, d=128, 4 layers), 1 camera.

    python benchmarks/bench_select_action.py [--configs paper demo] [--repeats 5] [--out benchmarks/results]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def build_policy(name: str, workdir: Path):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_arvrm import ARVRMConfig, ARVRMPolicy

    if name == "paper":
        from transformers import ViTMAEConfig, ViTMAEModel

        mae_dir = workdir / "vit_mae_base_random"
        if not mae_dir.exists():
            ViTMAEModel(ViTMAEConfig(mask_ratio=0.0)).save_pretrained(mae_dir)  # ViT-B/16 defaults
        fields = {"text_encoder": "offline:minilm", "image_encoder": str(mae_dir)}
        cameras, size = ("observation.images.static", "observation.images.gripper"), (200, 200)
    elif name == "demo":
        fields = json.loads((ROOT / "configs/policy/arvrm_small_cpu.json").read_text())["policy"]
        fields.pop("type")
        cameras, size = ("observation.image",), (128, 128)
    else:
        raise ValueError(name)
    config = ARVRMConfig(**{**fields, "device": "cpu", "push_to_hub": False})
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (4,))}
    for cam in cameras:
        config.input_features[cam] = PolicyFeature(FeatureType.VISUAL, (3, *size))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    return ARVRMPolicy(config).eval()


class PeakRSS:
    """Peak resident-set size above the level at entry, sampled every millisecond."""

    def __enter__(self):
        import psutil

        self.proc = psutil.Process()
        self.base = self.peak = self.proc.memory_info().rss
        self._stop = False
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        return self

    def _poll(self):
        while not self._stop:
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(0.001)

    def __exit__(self, *exc):
        self._stop = True
        self._thread.join()

    @property
    def growth_mib(self) -> float:
        return (self.peak - self.base) / 2**20


def run_variant(config_name: str, variant: str, repeats: int, workdir: Path) -> dict:
    """Runs in a subprocess: time one control step at each history length."""
    import torch

    torch.manual_seed(0)
    policy = build_policy(config_name, workdir)
    cameras = policy.camera_keys
    shape = policy.config.image_features[cameras[0]].shape
    horizon = policy.config.history_length
    task = ["pick up the red block and place it in the drawer"]

    def step_batch():
        batch = {"observation.state": torch.randn(1, 4), "task": task}
        batch.update({cam: torch.rand(1, *shape) for cam in cameras})
        return batch

    def window_batch(h):
        batch = {"observation.state": torch.randn(1, h, 4), "task": task}
        batch.update({cam: torch.rand(1, h, *shape) for cam in cameras})
        return batch

    policy.select_action(step_batch())  # warm-up (text cache, allocator)
    latency_ms = {}
    with PeakRSS() as mem:
        for h in range(1, horizon + 1):
            times = []
            for _ in range(repeats):
                if variant == "cached":
                    policy.reset()
                    for _ in range(h - 1):
                        policy.select_action(step_batch())
                    batch = step_batch()
                    start = time.perf_counter()
                    policy.select_action(batch)
                else:
                    batch = window_batch(h)
                    start = time.perf_counter()
                    policy.predict_window(batch)
                times.append((time.perf_counter() - start) * 1e3)
            latency_ms[h] = sorted(times)[len(times) // 2]
    return {
        "config": config_name,
        "variant": variant,
        "cameras": len(cameras),
        "trainable_params": sum(p.numel() for p in policy.model.parameters()),
        "latency_ms": latency_ms,
        "peak_rss_growth_mib": mem.growth_mib,
        "threads": torch.get_num_threads(),
    }


def table(results: list[dict]) -> str:
    lines = []
    for config_name in dict.fromkeys(r["config"] for r in results):
        rows = {r["variant"]: r for r in results if r["config"] == config_name}
        cached, full = rows["cached"], rows["re-encode"]
        lines.append(
            f"\n### {config_name}: {cached['cameras']} camera(s), {cached['trainable_params'] / 1e6:.2f}M trainable "
            f"parameters, {cached['threads']} threads"
        )
        lines.append("| history h | cached ms/step | re-encode ms/step | speed-up |")
        lines.append("|---:|---:|---:|---:|")
        for h, t_cached in cached["latency_ms"].items():
            t_full = full["latency_ms"][h]
            lines.append(f"| {h} | {t_cached:.1f} | {t_full:.1f} | {t_full / t_cached:.2f}x |")
        lines.append(
            f"| peak RSS growth | {cached['peak_rss_growth_mib']:.0f} MiB | {full['peak_rss_growth_mib']:.0f} MiB | |"
        )
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=["paper", "demo"], choices=["paper", "demo"])
    parser.add_argument("--repeats", type=int, default=5, help="timed steps per history length (median reported)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--_child", nargs=3, metavar=("CONFIG", "VARIANT", "WORKDIR"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args._child:
        config_name, variant, workdir = args._child
        print(json.dumps(run_variant(config_name, variant, args.repeats, Path(workdir))))
        return

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    results = []
    with tempfile.TemporaryDirectory() as workdir:
        for config_name in args.configs:
            for variant in ("cached", "re-encode"):
                print(f"running {config_name} / {variant} ...", file=sys.stderr, flush=True)
                out = subprocess.run(
                    [sys.executable, __file__, "--repeats", str(args.repeats), "--_child", config_name, variant, workdir],
                    capture_output=True, text=True, check=True,
                ).stdout
                results.append(json.loads(out.strip().splitlines()[-1]))
    report = table(results)
    print(report)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "select_action.json").write_text(json.dumps(results, indent=2))
    (args.out / "select_action.md").write_text(report + "\n")


if __name__ == "__main__":
    main()
