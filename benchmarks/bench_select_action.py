"""Per-control-step latency and memory of ARVRM inference: cached history vs re-encoding every frame.

For each configuration and history length h = 1..H, one control step is timed with
  * cached:    ``policy.select_action`` (encodes only the new frames; past steps' tokens are kept),
  * re-encode: ``policy.predict_window`` over the same h steps (what GR-1's reference does each step:
               all h frames of every camera through the frozen encoder again).
Both variants are timed in one process, alternating repeat by repeat: timed in separate processes
minutes apart (as this script did before), they saw different loads on a shared machine, which is
how the committed results once showed the first step after reset() at 1,200 ms cached against
586 ms re-encoded, though at h = 1 both run the same computation (encode the step's frames, one
transformer pass over one step). Peak memory is the resident-set growth above the loaded model
while the steps run (sampled by a psutil thread every millisecond), per variant, each in its own
subprocess.

For the paper configuration, at a full window, it also times side by side: the cached step, its
parts (the frozen encoder on the new frames; one transformer pass over the window's cached
tokens), the cached step with the trainable core in fp32, GR-1's computation in fp32
(``predict_window`` with fp32 encoders and core: all 2 x 10 frames re-encoded) and an
independent fp32 ViT-MAE over the same 20 frames. The encoders run in the config's
``frozen_encoder_precision`` and the core in its ``inference_precision`` (both "auto", as in
``arvrm_paper.json``: bf16 on this CPU's AMX) unless named fp32. The largest action difference
between the core in bf16 and in fp32 over the timed steps is reported too (random weights), and
the stretch goal's INT8 encoder: PyTorch's dynamic INT8 quantisation of the ViT's Linear layers
(``torch.ao.quantization.quantize_dynamic``, oneDNN/fbgemm kernels) timed on the same new frames,
with its features' cosine to fp32.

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
import copy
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
        # inference_precision as configs/policy/arvrm_paper.json sets it
        fields = {"text_encoder": "offline:minilm", "image_encoder": str(mae_dir), "inference_precision": "auto"}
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


def batches(policy):
    """Makers of one control step's batch and of a window of h steps' batch."""
    import torch

    cameras = policy.camera_keys
    shape = policy.config.image_features[cameras[0]].shape
    task = ["pick up the red block and place it in the drawer"]

    def step_batch():
        batch = {"observation.state": torch.randn(1, 4), "task": task}
        batch.update({cam: torch.rand(1, *shape) for cam in cameras})
        return batch

    def window_batch(h):
        batch = {"observation.state": torch.randn(1, h, 4), "task": task}
        batch.update({cam: torch.rand(1, h, *shape) for cam in cameras})
        return batch

    return step_batch, window_batch


def time_cached(policy, step_batch, h: int) -> float:
    """ms of the h-th select_action after reset() (the h-1 before it untimed)."""
    policy.reset()
    for _ in range(h - 1):
        policy.select_action(step_batch())
    batch = step_batch()
    start = time.perf_counter()
    policy.select_action(batch)
    return (time.perf_counter() - start) * 1e3


def time_call(fn, *args) -> float:
    start = time.perf_counter()
    fn(*args)
    return (time.perf_counter() - start) * 1e3


def median(times: list[float]) -> float:
    return sorted(times)[len(times) // 2]


def run_timing(config_name: str, repeats: int, workdir: Path) -> dict:
    """Runs in a subprocess: both variants at each history length, interleaved repeat by repeat
    (on a shared machine, variants timed minutes apart see different loads)."""
    import torch

    torch.manual_seed(0)
    policy = build_policy(config_name, workdir)
    step_batch, window_batch = batches(policy)
    policy.select_action(step_batch())  # warm-up (text cache, allocator)
    policy.predict_window(window_batch(1))
    latency = {"cached": {}, "re-encode": {}}
    for h in range(1, policy.config.history_length + 1):
        times = {"cached": [], "re-encode": []}
        for _ in range(repeats):
            times["cached"].append(time_cached(policy, step_batch, h))
            batch = window_batch(h)
            times["re-encode"].append(time_call(policy.predict_window, batch))
        for variant, t in times.items():
            latency[variant][h] = median(t)
    out = {
        "config": config_name,
        "cameras": len(policy.camera_keys),
        "trainable_params": sum(p.numel() for p in policy.model.parameters()),
        "encoder_dtype": str(policy.image_encoder.compute_dtype),
        "latency_ms": latency,
        "threads": torch.get_num_threads(),
    }
    if config_name == "paper":
        out["full_window"] = full_window(policy, step_batch, window_batch, repeats, workdir)
    return out


def full_window(policy, step_batch, window_batch, repeats: int, workdir: Path) -> dict:
    """At a full window (h = history_length), interleaved: the cached step; its parts (the
    encoder on the new frames, one transformer pass over the window); GR-1's computation in fp32
    (``predict_window`` re-encoding all h steps' frames with fp32 encoders); and an independent
    fp32 ViT-MAE over the same frames (the encoder floor of that reference)."""
    import torch
    from transformers import ViTMAEModel

    h = policy.config.history_length
    precision, core_precision = policy.image_encoder.precision, policy.config.inference_precision
    mae = ViTMAEModel.from_pretrained(workdir / "vit_mae_base_random").eval()
    frames = torch.rand(h * len(policy.camera_keys), 3, 224, 224)
    new_frames = policy._camera_frames(step_batch(), has_time=False)
    lang = policy._language(step_batch())
    policy.reset()
    for _ in range(h):
        policy.select_action(step_batch())
    window = torch.stack(policy._window_of(policy._history), dim=1)
    valid = torch.ones(window.shape[:2], dtype=torch.bool)

    def with_precision(encoders: str, core: str, fn, *args):
        policy.image_encoder.precision, policy.config.inference_precision = encoders, core
        try:
            return fn(*args)
        finally:
            policy.image_encoder.precision, policy.config.inference_precision = precision, core_precision

    def transformer_pass():
        with policy._acting_core() as core:
            core.act(lang, window, valid)

    encoder = policy.image_encoder
    pixels = (encoder.resize(new_frames.flatten(0, 2)) - encoder.mean) / encoder.std
    noise = torch.arange(encoder.num_patches, dtype=pixels.dtype).expand(pixels.shape[0], -1)  # no MAE shuffle
    int8 = torch.ao.quantization.quantize_dynamic(copy.deepcopy(encoder.backbone), {torch.nn.Linear}, dtype=torch.qint8)

    def features(model):
        return model(pixel_values=pixels, noise=noise).last_hidden_state.float().flatten(1)

    rows = {"cached step": [], "encoder on the new frames": [], "transformer pass over the window": [],
            "cached step, core in fp32": [], "fp32 re-encode (GR-1)": [], "independent fp32 ViT-MAE": [],
            "encoder on the new frames, dynamic INT8": []}  # fmt: skip
    drift = 0.0
    with torch.no_grad():
        for _ in range(repeats):
            rows["cached step"].append(time_cached(policy, step_batch, h))
            rows["encoder on the new frames"].append(time_call(policy._encode_frames, new_frames))
            rows["transformer pass over the window"].append(time_call(transformer_pass))
            rows["cached step, core in fp32"].append(with_precision(precision, "fp32", time_cached, policy, step_batch, h))
            batch = window_batch(h)
            rows["fp32 re-encode (GR-1)"].append(time_call(with_precision, "fp32", "fp32", policy.predict_window, batch))
            rows["independent fp32 ViT-MAE"].append(time_call(lambda: mae(pixel_values=frames)))
            rows["encoder on the new frames, dynamic INT8"].append(time_call(features, int8))
            fp32_core = with_precision(precision, "fp32", policy.predict_window, batch)[:, -1]
            drift = max(drift, (policy.predict_window(batch)[:, -1] - fp32_core).abs().max().item())
        fp32_features = features(encoder.backbone)
        int8_cosine = torch.nn.functional.cosine_similarity(features(int8), fp32_features).min().item()
    return {"history": h, "encoder_precision": precision, "core_precision": core_precision,
            "max_action_drift_core_bf16": drift, "int8_encoder_min_cosine": int8_cosine,
            "ms": {k: median(v) for k, v in rows.items()}}  # fmt: skip


def run_memory(config_name: str, variant: str, workdir: Path) -> dict:
    """Runs in a subprocess: peak RSS growth of one variant over h = 1..H."""
    import torch

    torch.manual_seed(0)
    policy = build_policy(config_name, workdir)
    step_batch, window_batch = batches(policy)
    policy.select_action(step_batch())
    with PeakRSS() as mem:
        for h in range(1, policy.config.history_length + 1):
            if variant == "cached":
                time_cached(policy, step_batch, h)
            else:
                policy.predict_window(window_batch(h))
    return {"config": config_name, "variant": variant, "peak_rss_growth_mib": mem.growth_mib}


def table(results: list[dict], memory: list[dict]) -> str:
    lines = []
    for r in results:
        cached, full = r["latency_ms"]["cached"], r["latency_ms"]["re-encode"]
        rss = {m["variant"]: m["peak_rss_growth_mib"] for m in memory if m["config"] == r["config"]}
        lines.append(
            f"\n### {r['config']}: {r['cameras']} camera(s), {r['trainable_params'] / 1e6:.2f}M trainable "
            f"parameters, {r['threads']} threads, encoders in {r['encoder_dtype'].replace('torch.', '')}"
        )
        lines.append("| history h | cached ms/step | re-encode ms/step | speed-up |")
        lines.append("|---:|---:|---:|---:|")
        for h, t_cached in cached.items():
            lines.append(f"| {h} | {t_cached:.1f} | {full[h]:.1f} | {full[h] / t_cached:.2f}x |")
        lines.append(f"| peak RSS growth | {rss['cached']:.0f} MiB | {rss['re-encode']:.0f} MiB | |")
        if "full_window" in r:
            fw = r["full_window"]
            ms = fw["ms"]
            parts = ms["encoder on the new frames"] + ms["transformer pass over the window"]
            lines += [
                "",
                f"Full window (h = {fw['history']}), encoders in precision {fw['encoder_precision']!r}, core in "
                f"{fw['core_precision']!r}, interleaved:",
                "",
                "| computation | ms |",
                "|---|---:|",
                *(f"| {name} | {value:.1f} |" for name, value in ms.items()),
                "",
                f"Cached step vs GR-1's fp32 re-encode: {ms['fp32 re-encode (GR-1)'] / ms['cached step']:.1f}x faster; "
                f"vs the independent fp32 ViT-MAE over the same {2 * fw['history']} frames: "
                f"{ms['independent fp32 ViT-MAE'] / ms['cached step']:.1f}x. Cached step / (encoder on the new frames + "
                f"one transformer pass): {ms['cached step'] / parts:.2f}x. Core in fp32 instead: "
                f"{ms['fp32 re-encode (GR-1)'] / ms['cached step, core in fp32']:.1f}x faster than GR-1's fp32 "
                f"re-encode. Largest action difference, core in bf16 vs fp32 (same windows, random weights): "
                f"{fw['max_action_drift_core_bf16']:.4f}. Dynamic INT8 ViT: features' cosine to fp32 at least "
                f"{fw['int8_encoder_min_cosine']:.5f}.",
            ]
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
        if variant == "timing":
            print(json.dumps(run_timing(config_name, args.repeats, Path(workdir))))
        else:
            print(json.dumps(run_memory(config_name, variant, Path(workdir))))
        return

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    load_start = os.getloadavg()
    results, memory = [], []
    with tempfile.TemporaryDirectory() as workdir:
        for config_name in args.configs:
            for variant in ("timing", "cached", "re-encode"):
                print(f"running {config_name} / {variant} ...", file=sys.stderr, flush=True)
                out = subprocess.run(
                    [sys.executable, __file__, "--repeats", str(args.repeats), "--_child", config_name, variant, workdir],
                    capture_output=True, text=True, check=True,
                ).stdout
                (results if variant == "timing" else memory).append(json.loads(out.strip().splitlines()[-1]))
    report = table(results, memory)
    report += f"\n\nLoad average (1, 5, 15 min) at the start: {[round(x, 2) for x in load_start]}, at the end: "
    report += f"{[round(x, 2) for x in os.getloadavg()]}."
    print(report)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "select_action.json").write_text(json.dumps({"timing": results, "memory": memory}, indent=2))
    (args.out / "select_action.md").write_text(report + "\n")


if __name__ == "__main__":
    main()
