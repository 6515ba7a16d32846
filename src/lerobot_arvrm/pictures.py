"""``arvrm-pictures``: the learned analogical map and the human clips retrieved for a robot sample.

From a stage-2 checkpoint (human_branch "ar") it writes:

* ``analogical_map.png``: m (S robot components x K hand keypoints) as a heatmap, each column
  (hand keypoint) divided by its absolute sum over the components, as the paper's figure 4 shows
  it column-normalised; the raw m is what training uses. Keypoints are labelled with the
  MediaPipe codes 0-20 (fingertips and palm points marked as in the paper), components 0
  (grasper) to S-1 (root segment).
* ``retrieval.png`` (with ``--robot-repo-id``/``--robot-root``): for one robot sample, its window's
  camera-0 frames and, below, the top-J human windows with their hand keypoints drawn and their
  similarity (language + visual, the paper's score), as the paper's figure 3.

    arvrm-pictures --checkpoint outputs/train/.../pretrained_model --output outputs/pictures \\
        --robot-repo-id local/mt10 --robot-root data/mt10 --sample 120

Needs matplotlib (``pip install 'lerobot_policy_arvrm[plots]'``); ``retrieval.png`` also needs the
human dataset the policy was trained with (``--human-root`` overrides the checkpoint's path).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from .human.keypoints import FINGERTIPS, HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY, JOINT_NAMES, PALM, keypoints_from_feature

FRAMES_SHOWN = 5  # window steps drawn per row (evenly spaced, the last step always)


def component_names(num_components: int) -> list[str]:
    """The paper's codes: 0 is the grasper, the last the root segment."""
    names = [f"{i}" for i in range(num_components)]
    names[0] += " grasper"
    if num_components > 1:
        names[-1] += " root segment"
    return names


def draw_analogical_map(m: np.ndarray, alpha: float, path: Path) -> None:
    """m (S, K) -> a column-normalised heatmap PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, k = m.shape
    shown = m / np.clip(np.abs(m).sum(0, keepdims=True), 1e-12, None)
    fig, ax = plt.subplots(figsize=(0.45 * k + 2.5, 0.55 * s + 2.2))
    image = ax.imshow(shown, cmap="viridis", aspect="auto")
    ax.set_xticks(range(k), [f"{j}" for j in range(k)])
    ax.set_yticks(range(s), component_names(s))
    for j, label in enumerate(ax.get_xticklabels()):
        if j in FINGERTIPS:
            label.set_color("tab:red")
        elif j in PALM:
            label.set_color("tab:blue")
    ax.set_xlabel("hand keypoint (MediaPipe code; red: fingertips, blue: palm)")
    ax.set_ylabel("robot component")
    ax.set_title(f"Learned analogical map m (column-normalised), alpha = {alpha:.3f}")
    # Circle the strong links (the paper's red circles): a component holding well over its even
    # share of a joint's column.
    for row, col in zip(*np.nonzero(shown > 1.5 / s), strict=True):
        ax.add_patch(plt.Circle((col, row), 0.42, fill=False, color="red", linewidth=1.5))
    fig.colorbar(image, ax=ax, fraction=0.03, pad=0.02, label="share of the joint's |m| column")
    fig.text(0.01, 0.01, "joints: " + ", ".join(f"{j} {n}" for j, n in enumerate(JOINT_NAMES) if j in FINGERTIPS + PALM), fontsize=7)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _steps_shown(window: int) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(0, window - 1, min(FRAMES_SHOWN, window))})


def draw_retrieval(policy, robot_dataset, sample: int, human_dataset, path: Path) -> None:
    """The robot window of ``robot_dataset[sample]`` and its top-J human windows, one row each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .human.view import draw_hands

    item = robot_dataset[sample]
    batch = {k: (v[None] if torch.is_tensor(v) else [v] if isinstance(v, str) else v) for k, v in item.items()}
    lang, cls, step_valid = policy.retrieval_query(batch)
    frames = policy._camera_frames(batch, has_time=True)[:, :, :1]
    source = policy.human_source()
    if policy.config.retrieval_phase_weight:
        policy.set_robot_episodes(robot_dataset.meta)
    found = source.index.search(lang.float(), cls.float(), step_valid, k=source.num_retrieved,
                                query_progress=policy.phase_progress(batch))  # fmt: skip
    window = policy.config.history_length
    shown = _steps_shown(window)
    rows = 1 + source.num_retrieved
    fig, axes = plt.subplots(rows, len(shown), figsize=(2.0 * len(shown), 2.25 * rows), squeeze=False)
    for col, t in enumerate(shown):
        ax = axes[0, col]
        if step_valid[0, t]:
            ax.imshow(frames[0, t, 0].permute(1, 2, 0).clamp(0, 1).numpy())
        ax.set_title(f"t-{window - 1 - t}" if t < window - 1 else "t", fontsize=8)
        ax.set_axis_off()
    labels = [f"robot: {item['task']!r} (sample {sample})"]
    for j in range(source.num_retrieved):
        last = int(found.frame_indices[0, j])
        last_item = human_dataset[last]
        first_of_episode = last - int(last_item["frame_index"])
        for col, t in enumerate(shown):
            ax = axes[1 + j, col]
            index = last - (window - 1 - t)
            ax.set_axis_off()
            if index < first_of_episode:
                continue  # before the clip's first frame
            human = human_dataset[index]
            image = _image_of(human)
            ax.imshow(image)
            draw_hands(ax, keypoints_from_feature(human[HAND_KEYPOINTS_KEY].numpy()), human[HAND_PRESENT_KEY].numpy(), image.shape[1], image.shape[0])
            ax.set_xlim(0, image.shape[1])
            ax.set_ylim(image.shape[0], 0)
        labels.append(
            f"#{j + 1} {last_item['task']!r}: sim {found.scores[0, j]:.2f} = "
            f"lang {found.language[0, j]:.2f} + vis {found.visual[0, j]:.2f}"
        )
    visual = "mean" if policy.config.retrieval_vis_sum_normalize else "sum (the paper's score)"
    fig.suptitle(f"Retrieved human windows (score: cos(lang) + {visual} over steps of cos(frame))", fontsize=10)
    fig.subplots_adjust(left=0.02, right=0.98, top=0.86, bottom=0.02, hspace=0.5, wspace=0.05)
    for row, label in enumerate(labels):  # a caption above each row
        box = axes[row, 0].get_position()
        fig.text(box.x0, box.y1 + 0.045 / rows * 3, label, fontsize=9, weight="bold" if row == 0 else "normal")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _image_of(item: dict) -> np.ndarray:
    key = next(k for k in item if k.startswith("observation.images.") and not k.endswith("_is_pad"))
    image = item[key]
    image = image.float() / 255 if image.dtype == torch.uint8 else image
    return image.permute(1, 2, 0).clamp(0, 1).numpy()


def write_pictures(
    checkpoint: str | Path,
    output: str | Path,
    robot_repo_id: str | None = None,
    robot_root: str | Path | None = None,
    samples: list[int] | None = None,
    human_root: str | Path | None = None,
) -> list[Path]:
    """Write the pictures of a stage-2 checkpoint; returns the written paths.

    ``samples``: robot dataset indices whose retrieved windows are drawn, one ``retrieval_<i>.png``
    each; by default the first full window of every task (a task's retrieval can fail where
    another's succeeds, and one sample would hide it)."""
    from .modeling_arvrm import ARVRMPolicy

    policy = ARVRMPolicy.from_pretrained(str(checkpoint)).eval()
    config = policy.config
    if config.stage != "finetune" or config.human_branch != "ar":
        raise SystemExit(
            f"{checkpoint}: stage={config.stage!r}, human_branch={config.human_branch!r}; the analogical map "
            "exists only in stage-2 checkpoints trained with human_branch='ar'."
        )
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    written = [output / "analogical_map.png"]
    analogy = policy.model.analogy
    draw_analogical_map(analogy.m.detach().numpy(), analogy.alpha.item(), written[0])
    if robot_repo_id is None:
        return written

    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    if human_root is not None:
        config.human_root = str(human_root)
    meta = LeRobotDatasetMetadata(robot_repo_id, root=robot_root)
    deltas = [i / meta.fps for i in config.observation_delta_indices]
    keys = [config.camera_keys[0], "observation.state"]
    robot = LeRobotDataset(robot_repo_id, root=robot_root, delta_timestamps={k: deltas for k in keys})
    source = policy.human_source()
    human = LeRobotDataset(source.store.spec["repo_id"], root=config.human_root)
    if samples is None:
        samples = first_full_window_per_task(meta, config.robot_window_offsets)
    for sample in samples:
        if not 0 <= sample < len(robot):
            raise SystemExit(f"--sample {sample} is outside the robot dataset's {len(robot)} frames")
        written.append(output / f"retrieval_{sample}.png")
        with torch.no_grad():
            draw_retrieval(policy, robot, sample, human, written[-1])
    return written


def first_full_window_per_task(meta, offsets: list[int]) -> list[int]:
    """The frame of each task's first episode at which a robot window first holds no padding
    (or the episode's last frame, for an episode shorter than the window)."""
    first_episode: dict[int, tuple[int, int]] = {}
    for episode in meta.episodes:
        task = meta.tasks.loc[episode["tasks"][0], "task_index"]
        start, end = int(episode["dataset_from_index"]), int(episode["dataset_to_index"])
        first_episode.setdefault(int(task), (start, end))
    return [min(end - 1, start - offsets[0]) for _, (start, end) in sorted(first_episode.items())]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="arvrm-pictures", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a stage-2 `pretrained_model` directory")
    parser.add_argument("--output", required=True, help="directory for the PNG files")
    parser.add_argument("--robot-repo-id", help="robot dataset to take the retrieval example from")
    parser.add_argument("--robot-root", help="its local root")
    parser.add_argument(
        "--sample", type=int, action="append", dest="samples",
        help="robot dataset index to draw the retrieval of (repeatable; default: the first full window of every task)",
    )  # fmt: skip
    parser.add_argument("--human-root", help="the human dataset, if it moved since training")
    args = parser.parse_args(argv)
    for path in write_pictures(args.checkpoint, args.output, args.robot_repo_id, args.robot_root, args.samples, args.human_root):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
