"""ALOHA transfer-cube generator: success rate per noise setting and generation speed (steps/s).

    python bench/bench_aloha_generate.py                       # rates on 50 seeds, no cameras
    python bench/bench_aloha_generate.py --speed-episodes 5    # + speed with the default camera

Success-rate runs render nothing (physics only: both phases), which is what decides success;
the speed run renders the default wrist camera at 64x64, as `generate aloha-transfer-cube` does.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

NOISE = ["", "ee_xyz=0.01", "box_xy_std=0.01", "box_xy_std=0.02", "action_std=0.02", "action_std=0.05"]


def main() -> None:
    from ldp_data.sim.aloha import GeneratorConfig, NoiseConfig, TransferCubeGenerator

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50, help="seeds per noise setting")
    ap.add_argument("--noise", nargs="*", default=NOISE)
    ap.add_argument("--speed-episodes", type=int, default=3)
    ap.add_argument("--cameras", default="right_wrist")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--horizon", type=int, default=400, help="steps per episode")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    a = ap.parse_args()
    if a.smoke:
        a.episodes, a.noise, a.speed_episodes, a.image_size, a.horizon = 1, ["", "action_std=0.02"], 1, 16, 20

    for spec in a.noise:
        cfg = GeneratorConfig(episodes=a.episodes, seed=0, cameras=[], noise=NoiseConfig.parse(spec), horizon=a.horizon)
        t0 = time.perf_counter()
        with TransferCubeGenerator(cfg) as gen:
            eps = [gen.episode(i) for i in range(a.episodes)]
        wall = time.perf_counter() - t0
        ok = sum(e.success for e in eps)
        levels = [sum(e.max_reward == k for e in eps) for k in range(5)]
        print(f"noise {spec or 'none':<18} success {ok:>3}/{a.episodes} ({100 * ok / a.episodes:5.1f}%)  "
              f"max-reward counts 0..4 {levels}  {a.episodes * a.horizon / wall:6.0f} steps/s (no camera)")  # fmt: skip
    if a.speed_episodes:
        cams = [c for c in a.cameras.split(",") if c]
        cfg = GeneratorConfig(episodes=a.speed_episodes, seed=0, cameras=cams,
                              image_height=a.image_size, image_width=a.image_size, horizon=a.horizon)  # fmt: skip
        t0 = time.perf_counter()
        with TransferCubeGenerator(cfg) as gen:
            eps = [gen.episode(i) for i in range(a.speed_episodes)]
        wall = time.perf_counter() - t0
        ok = sum(e.success for e in eps)
        print(f"speed: {a.speed_episodes} episodes x {a.horizon} steps, cameras {cams} at {a.image_size}x{a.image_size}: "
              f"{wall:.1f} s, {a.speed_episodes * a.horizon / wall:.1f} steps/s, {wall / a.speed_episodes:.1f} s/episode, "
              f"success {ok}/{a.speed_episodes}")  # fmt: skip


if __name__ == "__main__":
    main()
