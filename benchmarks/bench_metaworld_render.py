"""Env steps/s of Meta-World with rendering: LeRobot's env (480x480, shadows) vs arvrm_metaworld.

Usage (CPU; MUJOCO_GL=egl or osmesa):

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_metaworld_render.py --task reach-v3 --steps 100

Each configuration gets a fresh env, one reset(seed) plus 5 warm-up steps (GL context creation and
the first render are not timed), then ``--steps`` timed ``env.step`` calls with seeded uniform random
actions (every step renders one observation frame, as in lerobot-eval). Configurations:

* ``lerobot``: ``lerobot.envs.metaworld.MetaworldEnv`` (``--env.type=metaworld``): 480x480, shadows.
* ``arvrm ...``: ``ArvrmMetaworldGymEnv`` (``--env.type=arvrm_metaworld``) at 128x128 without
  shadows: as the first wave rendered it (Meta-World's 640x480 offscreen framebuffer, MuJoCo's
  4x anti-aliasing, reflections), then with each of today's render settings added in turn, the
  last row being the defaults. Writes ``results/metaworld_render.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def _bench(env, steps: int, seed: int) -> tuple[float, "np.ndarray"]:
    """(steps/s, the frames of the timed steps)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps + 5, 4)).astype(np.float32)
    env.reset(seed=seed)
    for a in actions[:5]:  # warm-up: GL context creation and first renders are not timed
        env.step(a)
    frames = []
    t0 = time.perf_counter()
    for a in actions[5:]:
        frames.append(env.step(a)[0]["pixels"])
    return steps / (time.perf_counter() - t0), np.stack(frames)


def _first_wave_render(env):
    """The env as the first wave rendered it: Meta-World's 640 x 480 offscreen framebuffer,
    MuJoCo's 4x anti-aliasing and reflections (the viewer is made again with those)."""
    env._ensure_env()
    model, renderer = env._env.model, env._env.mujoco_renderer
    for viewer in renderer._viewers.values():
        viewer.close()
    renderer._viewers.clear()
    renderer.viewer = None
    model.vis.global_.offwidth, model.vis.global_.offheight = 640, 480
    model.vis.quality.offsamples = 4
    return env


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="reach-v3")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = p.parse_args()

    from lerobot.envs.metaworld import MetaworldEnv

    from lerobot_arvrm.envs.metaworld_sim import ArvrmMetaworldGymEnv

    def arvrm(**kw):
        return lambda: ArvrmMetaworldGymEnv(args.task, **kw)

    configs = [
        ("lerobot metaworld 480x480, shadows", lambda: MetaworldEnv(args.task, obs_type="pixels_agent_pos")),
        ("arvrm 128x128 as in the first wave (640x480 framebuffer, MSAA 4, reflections)",
         lambda: _first_wave_render(ArvrmMetaworldGymEnv(args.task, multisamples=4, reflections=True))),
        ("arvrm 128x128, viewport framebuffer, MSAA 4, reflections", arvrm(multisamples=4, reflections=True)),
        ("arvrm 128x128, viewport framebuffer, no MSAA, reflections", arvrm(multisamples=0, reflections=True)),
        ("arvrm_metaworld defaults: 128x128, viewport framebuffer, no MSAA, no reflections", arvrm()),
    ]  # fmt: skip
    load_before = os.getloadavg()
    rows, reference = [], None
    for name, make in configs:
        env = make()
        try:
            sps, frames = _bench(env, args.steps, args.seed)
        finally:
            env.close()
        row = {"config": name, "steps_per_s": sps, "ms_per_step": 1000.0 / sps}
        if name.startswith("arvrm"):
            reference = frames if reference is None else reference
            diff = np.abs(frames.astype(int) - reference.astype(int))
            row.update(mean_abs_pixel_diff=float(diff.mean()), pixels_changed=float((diff.sum(-1) > 0).mean()))
        rows.append(row)
        print(row, flush=True)
    lines = [
        "# Meta-World env steps/s with rendering: LeRobot's env vs arvrm_metaworld's render settings",
        "",
        f"`benchmarks/bench_metaworld_render.py --task {args.task} --steps {args.steps}`: one env per row, "
        f"{args.steps} timed steps with seeded random actions after 5 warm-up steps, each step renders the "
        f"observation frame; MUJOCO_GL={os.environ.get('MUJOCO_GL')} (Mesa llvmpipe on this CPU). Pixel "
        "differences are against the first arvrm row, frame by frame (same seed, same actions, same states).",
        "",
        "| config | env steps/s | ms/step | mean abs pixel diff (of 255) | share of pixels changed |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        diff = f"{r['mean_abs_pixel_diff']:.2f} | {100 * r['pixels_changed']:.1f}%" if "mean_abs_pixel_diff" in r else "- | -"
        lines.append(f"| {r['config']} | {r['steps_per_s']:.1f} | {r['ms_per_step']:.1f} | {diff} |")
    lines += ["", f"Load average (1, 5, 15 min) before: {[round(x, 2) for x in load_before]}, after: "
              f"{[round(x, 2) for x in os.getloadavg()]}.", ""]  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "metaworld_render.md").write_text("\n".join(lines))
    (args.out / "metaworld_render.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2, default=str))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
