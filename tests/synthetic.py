"""A tiny LeRobotDataset v3 generated on the fly: moving-square images, state, action and tasks."""

from pathlib import Path

import numpy as np

TASKS = ("push the red block to the left", "open the drawer")


def make_robot_dataset(
    root: Path,
    episodes: int = 4,
    frames: int = 12,
    image_size: int = 32,
    cameras: tuple[str, ...] = ("observation.image",),
    with_state: bool = True,
    fps: int = 10,
):
    """Episodes in which a bright square moves with the (integrated) action."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {key: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]} for key in cameras}
    if with_state:
        features["observation.state"] = {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]}
    features["action"] = {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]}
    dataset = LeRobotDataset.create(repo_id="local/synthetic", fps=fps, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        task = TASKS[ep % len(TASKS)]
        direction = 1.0 if ep % 2 == 0 else -1.0
        pos = rng.uniform(-0.2, 0.2, size=4).astype(np.float32)
        for _ in range(frames):
            action = np.array([direction * 0.05, 0.02, 0.0, direction], dtype=np.float32)
            frame = {"action": action, "task": task}
            if with_state:
                frame["observation.state"] = pos.copy()
            for key in cameras:
                img = np.zeros((image_size, image_size, 3), dtype=np.uint8)
                cx = int((pos[0] + 1) / 2 * (image_size - 6))
                img[10:16, cx : cx + 6] = (255, 40, 40)
                frame[key] = img
            dataset.add_frame(frame)
            pos = pos + action * 0.5
        dataset.save_episode()
    dataset.finalize()
    return dataset


HUMAN_TASKS = ("open the drawer", "pick up a cup", "push the red block to the left")
# One flat colour per human episode: frames of different episodes are far apart for the image
# encoder, frames of the same episode identical, so the nearest human window is known.
HUMAN_COLOURS = ((230, 40, 40), (40, 200, 60), (50, 60, 220), (220, 200, 40), (200, 60, 200), (40, 200, 200))


def make_human_dataset(root: Path, episodes: int = 3, frames: int = 6, image_size: int = 32, fps: int = 3):
    """A human keypoint dataset as arvrm-convert-human writes it (images instead of video for speed).

    Episode e: task ``HUMAN_TASKS[e % 3]``, frames of colour ``HUMAN_COLOURS[e]``, a right hand
    whose wrist x is ``0.1 * e + 0.01 * t`` at frame t, and a left hand present on even frames.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_arvrm.human.convert import dataset_features
    from lerobot_arvrm.human.keypoints import keypoints_to_feature

    features = dataset_features(image_size, video=False)
    dataset = LeRobotDataset.create(repo_id="local/human", fps=fps, features=features, root=root, use_videos=False, robot_type="human")
    for ep in range(episodes):
        for t in range(frames):
            keypoints = np.zeros((2, 21, 3), dtype=np.float32)
            keypoints[1, :, 0] = 0.1 * ep + 0.01 * t
            keypoints[1, :, 1] = np.linspace(0.3, 0.6, 21)
            left = t % 2 == 0
            if left:
                keypoints[0, :, 0] = 0.8
            dataset.add_frame({
                "observation.images.ego": np.full((image_size, image_size, 3), HUMAN_COLOURS[ep], dtype=np.uint8),
                "observation.hand_keypoints": keypoints_to_feature(keypoints),
                "observation.hand_present": np.array([float(left), 1.0], dtype=np.float32),
                "task": HUMAN_TASKS[ep % len(HUMAN_TASKS)],
            })
        dataset.save_episode()
    dataset.finalize()
    return dataset
