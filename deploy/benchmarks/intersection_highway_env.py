"""highway-env's intersection-v0 (the Python original of shmrl's `intersection`): env steps per
second with uniform random actions in one process, resets included, as JSON on stdout.

Needs highway-env==1.12.1 (deploy/bench installs it into .venv)."""

import argparse
import importlib.metadata
import json
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--min-seconds", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    env = gym.make("intersection-v0")
    rng = np.random.default_rng(args.seed)
    n_actions = int(env.action_space.n)

    def run(until: float) -> tuple[int, int]:
        steps = episodes = 0
        env.reset(seed=args.seed)
        while True:
            _, _, terminated, truncated, _ = env.step(int(rng.integers(n_actions)))
            steps += 1
            if terminated or truncated:
                episodes += 1
                env.reset()
            if time.perf_counter() >= until:
                return steps, episodes

    run(time.perf_counter() + 1.0)  # warm-up: imports, first resets
    cpu0, t0 = time.process_time(), time.perf_counter()
    steps, episodes = run(t0 + args.min_seconds)
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - cpu0
    print(
        json.dumps(
            {
                "impl": f"highway-env {importlib.metadata.version('highway-env')}",
                "env": "intersection-v0",
                "steps": steps,
                "episodes": episodes,
                "seconds": seconds,
                "cpu_seconds": cpu_seconds,
                "steps_per_s": steps / seconds,
                "steps_per_cpu_s": steps / cpu_seconds,
            }
        )
    )


if __name__ == "__main__":
    main()
