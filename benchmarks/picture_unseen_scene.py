"""The picture of ``--env.scene=unseen`` in docs/evaluation.md: the ladder's tasks in both looks.

Each column is one task at one reset seed; the top row is the training look (``scene=train``), the
bottom row the unseen one (``scene=unseen``): the same state, drawn differently.

    python benchmarks/picture_unseen_scene.py --out docs/figures/unseen_scene.png
"""

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lerobot_arvrm.envs.metaworld_sim import SCENES, make_gym_env

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/figures/unseen_scene.png")
    parser.add_argument("--tasks", default="button-press-topdown-v3,door-open-v3,plate-slide-v3,drawer-close-v3")
    parser.add_argument("--seed", type=int, default=1000, help="the reset seed of every task (lerobot-eval's first)")
    parser.add_argument("--size", type=int, default=256, help="rendered pixels per side (the policies see 128)")
    args = parser.parse_args()
    tasks = args.tasks.split(",")
    fig, axes = plt.subplots(len(SCENES), len(tasks), figsize=(2.6 * len(tasks), 2.8 * len(SCENES)), squeeze=False)
    for row, scene in enumerate(SCENES):
        for col, task in enumerate(tasks):
            env = make_gym_env(task, observation_width=args.size, observation_height=args.size, scene=scene)
            try:
                frame = env.reset(seed=args.seed)[0]["pixels"]
            finally:
                env.close()
            ax = axes[row][col]
            ax.imshow(frame)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(task, fontsize=9)
            if col == 0:
                ax.set_ylabel(f"--env.scene={scene}")
    fig.suptitle(f"the same states (reset seed {args.seed}) in the training look and the unseen one", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
