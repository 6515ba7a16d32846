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
