"""Env steps/s of Meta-World with rendering: LeRobot's env (480x480, shadows) vs arvrm_metaworld.

Usage (CPU; MUJOCO_GL=egl or osmesa):

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_metaworld_render.py --task reach-v3 --steps 100

Each configuration gets a fresh env, one reset(seed) plus 5 warm-up steps (GL context creation and
the first render are not timed), then ``--steps`` timed ``env.step`` calls with seeded uniform random
actions (every step renders one observation frame, as in lerobot-eval). Configurations:

* ``lerobot``: ``lerobot.envs.metaworld.MetaworldEnv`` (``--env.type=metaworld``): 480x480, shadows.
* ``arvrm WxH shadows=...``: ``ArvrmMetaworldGymEnv`` (``--env.type=arvrm_metaworld``).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def _bench(env, steps: int, seed: int) -> float:
    import numpy as np

    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps + 5, 4)).astype(np.float32)
    env.reset(seed=seed)
    for a in actions[:5]:  # warm-up: GL context creation and first renders are not timed
        env.step(a)
    t0 = time.perf_counter()
    for a in actions[5:]:
        env.step(a)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="reach-v3")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--all", action="store_true", help="also 480 no shadows, 128 shadows, 128 no MSAA")
    args = p.parse_args()

    from lerobot.envs.metaworld import MetaworldEnv

    from lerobot_arvrm.envs.metaworld_sim import ArvrmMetaworldGymEnv

    configs = [("lerobot metaworld 480x480 shadows=on", lambda: MetaworldEnv(args.task, obs_type="pixels_agent_pos"))]
    if args.all:
        configs.append(
            ("arvrm 480x480 shadows=off", lambda: ArvrmMetaworldGymEnv(args.task, observation_width=480, observation_height=480))
        )
        configs.append(("arvrm 128x128 shadows=on", lambda: ArvrmMetaworldGymEnv(args.task, shadows=True)))
    configs.append(("arvrm_metaworld 128x128 shadows=off", lambda: ArvrmMetaworldGymEnv(args.task)))
    if args.all:

        def no_msaa():  # not an env option; shows what the scene's 4x MSAA costs on llvmpipe
            env = ArvrmMetaworldGymEnv(args.task)
            env._ensure_env()
            env._env.model.vis.quality.offsamples = 0
            return env

        configs.append(("arvrm 128x128 shadows=off offsamples=0", no_msaa))

    print(f"task={args.task} steps={args.steps} MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    for name, make in configs:
        env = make()
        try:
            sps = _bench(env, args.steps, args.seed)
        finally:
            env.close()
        print(f"{name:40s} {sps:7.1f} steps/s  ({1000.0 / sps:6.1f} ms/step)")


if __name__ == "__main__":
    main()
