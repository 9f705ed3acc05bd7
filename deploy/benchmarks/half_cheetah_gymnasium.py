"""Gymnasium HalfCheetah-v5 env steps per second: the baseline of `deploy/bench env`.

Uniformly random actions in [-1, 1] (float32, pre-drawn in rounds, as the Rust side draws them),
reset on episode end; whole rounds are timed until --min-seconds passed. One JSON object goes to
stdout.
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20_000, help="steps per timed round")
    p.add_argument("--min-seconds", type=float, default=3.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    env = gym.make("HalfCheetah-v5")
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)

    def run(n):
        actions = rng.uniform(-1.0, 1.0, size=(n, 6)).astype(np.float32)
        episodes = 0
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
                episodes += 1
        return episodes

    run(min(args.steps, 2_000))  # warm-up
    steps = episodes = 0
    wall0, cpu0 = time.perf_counter(), time.process_time()
    while True:
        episodes += run(args.steps)
        steps += args.steps
        if time.perf_counter() - wall0 >= args.min_seconds:
            break
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(json.dumps({
        "impl": f"gymnasium {gym.__version__} HalfCheetah-v5",
        "steps": steps,
        "episodes": episodes,
        "seconds": wall,
        "cpu_seconds": cpu,
        "steps_per_s": steps / wall,
        "steps_per_cpu_s": steps / cpu,
    }))


if __name__ == "__main__":
    main()
