"""Stage-2 training throughput with retrieval of human windows on and off, side by side.

Rows (same robot batches, same model size, one process):

* ``off``: ``human_branch=none`` (GR-1-style robot training): the reference.
* ``replay`` / ``ar``: the policy retrieves the top-J human windows of every robot sample inside
  ``forward`` (as in lerobot-train) from the feature store and runs them through the transformer.
* ``ar, every window copy run``: the same AR training with the transformer run on each of the
  B x J retrieved windows, also on repeats of one window (before ``HumanWindows.distinct``): the
  reference for running each distinct window once; the share of distinct windows is reported.
* ``ar, windows attached``: the same AR training on batches whose windows were retrieved
  beforehand (what ``RetrievalCollate`` gives a DataLoader, whose workers would overlap it with
  the step): the method's extra compute without the lookup, so ``ar`` minus this row is what
  retrieval inside the step costs;
* the retrieval alone (search + gathering the windows from the store), per batch;
* the reference for the store: producing the same windows without it, by decoding the human
  frames from the LeRobotDataset and running the frozen image encoder on them, per batch.
* a profile of the AR step by phase: frozen encoder, retrieval search, gathering the windows,
  the human branch's forward, the rest of the forward, backward, optimizer.

Each row first runs its batches once (filling the frame-feature caches, as an epoch of training
does), then times REPEATS more passes and keeps the fastest. Forward + backward + AdamW step;
samples/s = batch x steps / s.

    .venv/bin/python benchmarks/bench_train_throughput.py --robot-root outputs/demo/robot \\
        --human-root outputs/demo/human

(``make demo`` makes both datasets.) Writes ``benchmarks/results/train_throughput.{md,json}``.
"""

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from lerobot_arvrm.retrieval.windows import HumanWindows  # noqa: E402

RESULTS = Path(__file__).parent / "results"
CONFIG = Path(__file__).parents[1] / "configs" / "policy" / "arvrm_small_cpu.json"
ATTACHED = "ar, windows attached"
COPIES = "ar, every window copy run"
# Timed passes per row, of which the fastest counts: on a small shared CPU one pass varies by
# +-20%, more than the retrieval's share of a step.
REPEATS = 3


def make_policy(branch: str, meta, args):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_arvrm import ARVRMPolicy

    fields = json.loads(CONFIG.read_text())["policy"]
    fields.pop("type")
    # Throughput only: the keypoint modules' weights do not change the cost of a step.
    fields.update(human_branch=branch, human_root=str(args.human_root), human_repo_id=args.human_repo_id,
                  allow_untrained_keypoint_modules=True,
                  num_retrieved=args.num_retrieved, retrieval_shortlist=args.retrieval_shortlist)  # fmt: skip
    config = PreTrainedConfig.get_choice_class("arvrm")(**fields)
    features = dataset_to_policy_features(meta.features)
    config.output_features = {k: v for k, v in features.items() if k == "action"}
    config.input_features = {k: v for k, v in features.items() if k != "action"}
    torch.manual_seed(0)
    return ARVRMPolicy(config).train()


def robot_batches(policy, args) -> list[dict]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_arvrm.processor_arvrm import make_arvrm_pre_post_processors

    meta_fps = LeRobotDataset(args.robot_repo_id, root=args.robot_root).meta.fps
    deltas = [i / meta_fps for i in policy.config.observation_delta_indices]
    keys = [*policy.config.image_features, "observation.state", "action"]
    dataset = LeRobotDataset(args.robot_repo_id, root=args.robot_root, delta_timestamps={k: deltas for k in keys})
    preprocessor, _ = make_arvrm_pre_post_processors(policy.config, dataset.meta.stats)
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True, generator=torch.Generator().manual_seed(0))
    batches = []
    for batch in loader:
        batches.append(preprocessor(batch))
        if len(batches) == args.steps:
            return batches
    raise SystemExit(f"the robot dataset gives only {len(batches)} batches of {args.batch_size}; lower --steps")


def time_training(policy, batches) -> float:
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())

    def one_pass():
        for batch in batches:
            loss, _ = policy.forward(batch)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

    one_pass()  # warm-up: fills the frame-feature caches, builds the store / index
    passes = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        one_pass()
        passes.append(time.perf_counter() - start)
    return min(passes)


def throughput(seconds: float, batches: list[dict], args) -> dict:
    return {"seconds": seconds, "samples_per_s": args.batch_size * len(batches) / seconds}


def time_retrieval(policy, batches, args) -> tuple[float, float]:
    """Seconds per batch of (search + gather from the store, decode + encode instead of the store)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    human = LeRobotDataset(args.human_repo_id, root=args.human_root)
    camera = human.meta.camera_keys[0]
    retrieval, without_store = 0.0, 0.0
    source = policy.human_source()
    for batch in batches:
        # The robot features come from the forward pass in training; only the lookup is timed.
        query = policy.retrieval_query(batch)
        start = time.perf_counter()
        windows = source.retrieve(*query)
        retrieval += time.perf_counter() - start
        start = time.perf_counter()
        t = windows.step_valid.shape[-1]
        ids = windows.frame_index.flatten()[:, None] - torch.arange(t - 1, -1, -1)
        ids = ids[windows.step_valid.flatten(0, 1)]
        frames = torch.stack([human[int(i)][camera] for i in ids])
        with torch.no_grad():
            policy.image_encoder(frames)
        without_store += time.perf_counter() - start
    return retrieval / len(batches), without_store / len(batches)


class PhaseTimer:
    """Seconds spent inside wrapped callables, by phase (wrappers on the instances only)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def wrap(self, owner, name: str, phase: str) -> None:
        fn = getattr(owner, name)

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[phase] = self.seconds.get(phase, 0.0) + time.perf_counter() - start

        setattr(owner, name, timed)


def profile_ar_step(policy, batches) -> dict:
    """Milliseconds per stage-2 AR step by phase (after a warm-up pass that fills the caches):
    frozen encoder (robot frames, cache lookups included), retrieval search, gathering the
    windows from the store, the human branch's forward (``human_window``: keypoint tokens,
    resampler, transformer over J windows), the rest of the forward (robot window, heads,
    analogical map, losses), backward, optimizer step."""
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())

    def step(batch, timer=None):
        start = time.perf_counter()
        loss, _ = policy.forward(batch)
        forward = time.perf_counter()
        optimizer.zero_grad()
        loss.backward()
        backward = time.perf_counter()
        optimizer.step()
        if timer is not None:
            for phase, seconds in (("forward", forward - start), ("backward", backward - forward),
                                   ("optimizer (zero_grad + AdamW step)", time.perf_counter() - backward)):  # fmt: skip
                timer.seconds[phase] = timer.seconds.get(phase, 0.0) + seconds

    for batch in batches:
        step(batch)  # warm-up: caches, store and index
    timer = PhaseTimer()
    source = policy.human_source()
    timer.wrap(policy, "_encode_frames", "frozen image encoder")
    timer.wrap(source.index, "search", "retrieval search")
    timer.wrap(source.store, "windows", "gather windows from the store")
    timer.wrap(policy.model, "human_window", "human branch forward")
    for batch in batches:
        step(batch, timer)
    ms = {phase: 1e3 * seconds / len(batches) for phase, seconds in timer.seconds.items()}
    inner = ("frozen image encoder", "retrieval search", "gather windows from the store", "human branch forward")
    ms["rest of the forward"] = ms["forward"] - sum(ms.get(p, 0.0) for p in inner)
    return ms


@contextlib.contextmanager
def every_window_copy_run():
    """The human branch as before ``HumanWindows.distinct``: every retrieved window, repeats too."""
    original = HumanWindows.distinct
    HumanWindows.distinct = lambda self: (self, torch.arange(len(self.frame_index)))
    try:
        yield
    finally:
        HumanWindows.distinct = original


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robot-repo-id", default="local/arvrm_demo")
    parser.add_argument("--robot-root", type=Path, default=Path("outputs/demo/robot"))
    parser.add_argument("--human-repo-id", default="local/arvrm_demo_human")
    parser.add_argument("--human-root", type=Path, default=Path("outputs/demo/human"))
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--num-retrieved", type=int, default=2)
    parser.add_argument("--retrieval-shortlist", type=int, help="default: the demo's (a tenth of the human frames)")
    args = parser.parse_args()
    for root in (args.robot_root, args.human_root):
        if not (root / "meta" / "info.json").is_file():
            raise SystemExit(f"{root}: no LeRobotDataset; run `make demo` first (it writes both datasets)")
    if args.retrieval_shortlist is None:
        from lerobot_arvrm.demo import retrieval_shortlist

        args.retrieval_shortlist = retrieval_shortlist(args.human_root)
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(args.robot_repo_id, root=args.robot_root)
    rows = {}
    batches = None
    for branch in ("none", "replay", "ar"):
        policy = make_policy(branch, meta, args)
        if batches is None:
            batches = robot_batches(policy, args)
        rows[branch] = throughput(time_training(policy, batches), batches, args)
        print(branch, rows[branch], flush=True)
        if branch == "ar":
            rows["ar_step_profile_ms"] = profile_ar_step(policy, batches)
            rows["retrieval_s_per_batch"], rows["decode_encode_s_per_batch"] = time_retrieval(policy, batches, args)
            attached = [{**b, **policy.retrieve_human_windows(b).to_batch()} for b in batches]
            rows[ATTACHED] = throughput(time_training(make_policy(branch, meta, args), attached), batches, args)
            print(ATTACHED, rows[ATTACHED], flush=True)
            windows = [HumanWindows.from_batch(b).flatten() for b in attached]
            rows["distinct_window_share"] = sum(len(w.distinct()[0].frame_index) for w in windows) / sum(len(w.frame_index) for w in windows)
            with every_window_copy_run():
                rows[COPIES] = throughput(time_training(make_policy(branch, meta, args), batches), batches, args)
            print(COPIES, rows[COPIES], flush=True)

    off = rows["none"]["samples_per_s"]
    lines = [
        f"# Stage-2 training throughput, retrieval on vs off ({torch.get_num_threads()} threads, CPU)",
        "",
        f"`{' '.join(['benchmarks/bench_train_throughput.py', *sys.argv[1:]])}`; batch {args.batch_size}, "
        f"{len(batches)} steps per pass, fastest of {REPEATS} timed passes after a warm-up pass, J = {args.num_retrieved}, shortlist {args.retrieval_shortlist}, "
        "configs/policy/arvrm_small_cpu.json.",
        "",
        "| human_branch | samples/s | vs off |",
        "|---|---:|---:|",
        *(f"| {b} | {rows[b]['samples_per_s']:.2f} | {rows[b]['samples_per_s'] / off:.2f}x |" for b in ("none", "replay", "ar", COPIES, ATTACHED)),
        "",
        f"Distinct windows among the B x J retrieved: {100 * rows['distinct_window_share']:.0f}% (over the {len(batches)} batches); "
        f"running each once instead of every copy: x{rows['ar']['samples_per_s'] / rows[COPIES]['samples_per_s']:.2f} AR samples/s.",
        "",
        f"Retrieval alone (search + gather from the feature store, given the robot window's features): "
        f"{rows['retrieval_s_per_batch'] * 1000:.1f} ms per batch.",
        f"The same windows without the store (decode the human frames + frozen image encoder): "
        f"{rows['decode_encode_s_per_batch'] * 1000:.0f} ms per batch.",
        "",
        "## Profile of a stage-2 AR step (ms per step, mean over a pass after a warm-up pass)",
        "",
        "| phase | ms |",
        "|---|---:|",
        *(f"| {phase} | {ms:.1f} |" for phase, ms in rows["ar_step_profile_ms"].items()),
        "",
        "forward = frozen image encoder + retrieval search + gather + human branch forward + rest of the forward.",
        "",
        f"Load average (1, 5, 15 min) at the end: {[round(x, 2) for x in os.getloadavg()]}.",
        "",
    ]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "train_throughput.md").write_text("\n".join(lines))
    (RESULTS / "train_throughput.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, **rows}, indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
