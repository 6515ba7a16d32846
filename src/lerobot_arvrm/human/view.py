"""``arvrm-view-human``: a converted human episode's hand keypoints drawn over its frames.

Writes ``<output>/episode_<N>_sheet.png`` (a grid of the episode's frames, at most
``--sheet-frames`` of them, evenly spaced) and ``<output>/episode_<N>.mp4`` (every frame, at the
dataset's fps, H.264), each frame with both hands' 21 keypoints and bones (MediaPipe skeleton; left
and right hand in different colours; an absent hand is not drawn) and the task string as title.
Keypoints are fractions of the frame, so ``x * width``, ``y * height`` places them on the
stored frame, which is the whole original frame resized (``arvrm-convert-human``).

Needs matplotlib (``pip install 'lerobot_policy_arvrm[plots]'``).
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
from pathlib import Path

import numpy as np

from .convert import IMAGE_KEY
from .keypoints import HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY, HANDS, keypoints_from_feature

__all__ = ["HAND_BONES", "draw_hands", "main", "view_episode"]

#: The 21 bones of the MediaPipe hand skeleton (``HAND_CONNECTIONS``), canonical joint ids.
HAND_BONES = (
    (0, 1), (1, 2), (2, 3), (3, 4),  # thumb
    (0, 5), (5, 6), (6, 7), (7, 8),  # index
    (5, 9), (9, 10), (10, 11), (11, 12),  # middle
    (9, 13), (13, 14), (14, 15), (15, 16),  # ring
    (13, 17), (0, 17), (17, 18), (18, 19), (19, 20),  # pinky and the palm's edge
)  # fmt: skip
HAND_COLOURS = {"left": "tab:cyan", "right": "tab:orange"}
VIDEO_PIXELS = (480, 540)  # width, height of the MP4 (even, as yuv420p needs)


class ViewError(RuntimeError):
    """A user-facing error (missing dataset, episode out of range, not a human dataset)."""


def draw_hands(ax, keypoints: np.ndarray, present: np.ndarray, width: int, height: int) -> None:
    """Draw both hands on ``ax`` over a ``width x height`` image.

    Args:
        keypoints: ``(2, 21, 3)`` canonical keypoints (x, y fractions of the frame).
        present: ``(2,)``, nonzero where the hand is present; absent hands are not drawn.
    """
    for hand, name in enumerate(HANDS):
        if not present[hand]:
            continue
        x, y = keypoints[hand, :, 0] * width, keypoints[hand, :, 1] * height
        colour = HAND_COLOURS[name]
        for a, b in HAND_BONES:
            ax.plot([x[a], x[b]], [y[a], y[b]], color=colour, linewidth=1.2)
        ax.scatter(x, y, s=6, color=colour, edgecolors="white", linewidths=0.3, zorder=3)


def _show_frame(ax, frame: dict) -> None:
    image = frame["image"]
    ax.imshow(image)
    draw_hands(ax, frame["keypoints"], frame["present"], image.shape[1], image.shape[0])
    ax.set_xlim(0, image.shape[1])
    ax.set_ylim(image.shape[0], 0)
    ax.set_axis_off()


def _load_episode(root: Path, repo_id: str, episode: int) -> tuple[list[dict], str, int]:
    """The episode's frames (image uint8 HWC, keypoints, present), its task and the fps."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    if not (root / "meta" / "info.json").is_file():
        raise ViewError(f"--root {root}: no meta/info.json; pass a converted dataset directory")
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    missing = [
        k for k in (IMAGE_KEY, HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY) if k not in meta.features
    ]
    if missing:
        raise ViewError(
            f"{root / 'meta' / 'info.json'}: no features {missing}; this viewer reads datasets "
            "written by arvrm-convert-human"
        )
    if not 0 <= episode < meta.total_episodes:
        raise ViewError(f"--episode {episode}: {root} has episodes 0 to {meta.total_episodes - 1}")
    dataset = LeRobotDataset(repo_id, root=root, episodes=[episode])
    frames = []
    for i in range(len(dataset)):
        item = dataset[i]
        image = (item[IMAGE_KEY].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        frames.append(
            {
                "image": image,
                "keypoints": keypoints_from_feature(item[HAND_KEYPOINTS_KEY].numpy()),
                "present": item[HAND_PRESENT_KEY].numpy(),
            }
        )
    return frames, dataset[0]["task"], meta.fps


def _legend(fig) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=HAND_COLOURS[h], marker="o", label=f"{h} hand") for h in HANDS]
    fig.legend(handles=handles, loc="lower center", ncol=2, frameon=False, fontsize=8)


def write_contact_sheet(frames: list[dict], task: str, fps: int, path: Path, max_frames: int):
    """A grid of at most ``max_frames`` evenly spaced frames, titled with the task."""
    import matplotlib.pyplot as plt

    shown = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round())
    columns = min(len(shown), 6)
    rows = math.ceil(len(shown) / columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(2.0 * columns, 2.0 * rows + 0.8), squeeze=False
    )
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, index in zip(axes.flat, shown.astype(int), strict=False):
        _show_frame(ax, frames[index])
        ax.set_title(f"frame {index} ({index / fps:.2f} s)", fontsize=7)
    fig.suptitle(textwrap.fill(task, 80), fontsize=10)
    _legend(fig)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_video(frames: list[dict], task: str, fps: int, path: Path) -> None:
    """Every frame with its keypoints, as an H.264 MP4 at the dataset's fps."""
    import av
    import matplotlib.pyplot as plt

    width, height = VIDEO_PIXELS
    fig = plt.figure(figsize=(width / 100, height / 100), dpi=100)
    ax = fig.add_axes((0.02, 0.07, 0.96, 0.96 * width / height))
    fig.suptitle(textwrap.fill(task, 60), fontsize=10)
    _legend(fig)
    try:
        with av.open(str(path), "w") as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
            for frame in frames:
                ax.clear()
                _show_frame(ax, frame)
                fig.canvas.draw()
                pixels = np.asarray(fig.canvas.buffer_rgba())[..., :3]
                for packet in stream.encode(av.VideoFrame.from_ndarray(pixels, format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
    finally:
        plt.close(fig)


def view_episode(
    root: str | Path, repo_id: str, episode: int, output: str | Path, sheet_frames: int = 24
) -> tuple[Path, Path]:
    """Write the contact sheet and the MP4 of one episode; returns their paths."""
    try:
        import matplotlib

        matplotlib.use("Agg")
    except ImportError as e:
        raise ViewError(
            f"arvrm-view-human needs matplotlib ({e}): pip install 'lerobot_policy_arvrm[plots]'"
        ) from e
    root, output = Path(root).expanduser(), Path(output).expanduser()
    frames, task, fps = _load_episode(root, repo_id, episode)
    output.mkdir(parents=True, exist_ok=True)
    sheet = output / f"episode_{episode:06d}_sheet.png"
    video = output / f"episode_{episode:06d}.mp4"
    write_contact_sheet(frames, task, fps, sheet, sheet_frames)
    write_video(frames, task, fps, video)
    return sheet, video


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="arvrm-view-human",
        description="Draw the hand keypoints of one episode of an arvrm-convert-human dataset "
        "over its frames: a PNG contact sheet and an MP4.",
    )
    p.add_argument("--root", required=True, help="the dataset directory")
    p.add_argument("--repo-id", required=True)
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--output", required=True, help="directory for the PNG and the MP4")
    p.add_argument("--sheet-frames", type=int, default=24, help="frames on the contact sheet")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        sheet, video = view_episode(
            args.root, args.repo_id, args.episode, args.output, args.sheet_frames
        )
    except ViewError as e:
        print(f"arvrm-view-human: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {sheet} and {video}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
