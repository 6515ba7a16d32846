"""Run an ARVRM checkpoint in Meta-World from Python, step by step (what lerobot-eval does).

    python examples/rollout.py outputs/demo/train/checkpoints/last/pretrained_model --task reach-v3 --steps 100
"""

import argparse
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from lerobot.envs.utils import preprocess_observation  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402

from lerobot_arvrm import ARVRMPolicy  # noqa: E402
from lerobot_arvrm.envs.metaworld_sim import ArvrmMetaworldGymEnv  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a pretrained_model folder written by lerobot-train")
    parser.add_argument("--task", default="reach-v3")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()

    policy = ARVRMPolicy.from_pretrained(args.checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=args.checkpoint)
    size = policy.config.image_features["observation.image"].shape[1:]
    env = ArvrmMetaworldGymEnv(
        task=args.task, obs_type="pixels_agent_pos", observation_height=size[0], observation_width=size[1]
    )
    obs, _ = env.reset(seed=args.seed)
    policy.reset()  # a new episode: forget the history
    for step in range(args.steps):
        batch = preprocess_observation({k: v[None] for k, v in obs.items()})  # -> observation.* tensors
        batch["task"] = [env.task_description]
        with torch.inference_mode():
            action = post(policy.select_action(pre(batch)))
        obs, reward, terminated, truncated, info = env.step(action[0].numpy())
        if info.get("is_success") or terminated or truncated:
            break
    print(f"{args.task}: success={bool(info.get('is_success'))} after {step + 1} steps (reward {reward:.2f})")
    env.close()


if __name__ == "__main__":
    main()
