"""Steps/s of ``shmrl/Intersection-v0`` (the Rust port, from Python) against highway-env 1.12.1's
own ``intersection-v0``, both through ``gymnasium.make`` with the default intersection-v0 config,
uniformly random actions (drawn beforehand from one seeded generator), one thread, resets
counted in the time (each side resets when its episode ends).

Needs the shmrl module (deploy/setup) and highway-env==1.12.1 in the same venv; deploy/bench-python
installs highway-env on demand and runs this script:

    deploy/bench-python [--seconds S] [--highway-seconds S] [--json]

Prints both rates (steps per wall second and per CPU second) and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

# python/ (this script's folder) holds the sources of the shmrl package, not the built module:
# import the installed wheel instead
_here = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402


def measure(env, seconds: float, seed: int, min_steps: int, chunk: int) -> dict:
    """Steps ``env`` with random actions for at least ``seconds`` and ``min_steps``, reading the
    clock every ``chunk`` steps (so that the clock stays out of a fast env's time)."""
    n = int(env.action_space.n)
    actions = np.random.default_rng(seed).integers(0, n, size=1 << 16).tolist()
    env.reset(seed=seed)
    steps = episodes = 0
    wall0, cpu0 = time.perf_counter(), time.process_time()
    deadline = wall0 + seconds
    while steps < min_steps or time.perf_counter() < deadline:
        for _ in range(chunk):
            _, _, terminated, truncated, _ = env.step(actions[steps & 0xFFFF])
            steps += 1
            if terminated or truncated:
                episodes += 1
                env.reset()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return {
        "steps": steps,
        "episodes": episodes,
        "wall_s": wall,
        "cpu_s": cpu,
        "steps_per_s": steps / wall,
        "steps_per_cpu_s": steps / cpu,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="time of the shmrl side")
    parser.add_argument(
        "--highway-seconds", type=float, default=20.0, help="time of the highway-env side"
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")
    args = parser.parse_args()

    import shmrl  # noqa: F401  (registers shmrl/Intersection-v0)

    try:
        import highway_env  # noqa: F401  (registers intersection-v0)
    except ImportError:
        raise SystemExit(
            "highway-env is not installed: run deploy/bench-python (it installs "
            "highway-env==1.12.1 into .venv), or pip install highway-env==1.12.1"
        ) from None
    from importlib.metadata import version

    ours = gymnasium.make("shmrl/Intersection-v0")
    theirs = gymnasium.make("intersection-v0")
    assert ours.action_space.n == theirs.action_space.n, (ours.action_space, theirs.action_space)

    # warm-up: first-call costs (imports inside highway-env, caches, the first reset)
    measure(ours, 0.2, args.seed, 64, 64)
    measure(theirs, 0.0, args.seed, 3, 1)
    shmrl_rate = measure(ours, args.seconds, args.seed, 1000, 64)
    highway_rate = measure(theirs, args.highway_seconds, args.seed, 20, 1)
    result = {
        "env": "intersection (default intersection-v0 config), random actions, one thread",
        "cpus": os.cpu_count(),
        "highway_env": version("highway-env"),
        "gymnasium": version("gymnasium"),
        "shmrl": shmrl_rate,
        "highway_env_intersection_v0": highway_rate,
        "ratio_wall": shmrl_rate["steps_per_s"] / highway_rate["steps_per_s"],
        "ratio_cpu": shmrl_rate["steps_per_cpu_s"] / highway_rate["steps_per_cpu_s"],
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    for name, r in (("shmrl/Intersection-v0", shmrl_rate), ("highway-env intersection-v0", highway_rate)):
        print(
            f"{name:30} {r['steps_per_s']:12.1f} steps/s  {r['steps_per_cpu_s']:12.1f} steps/CPU-s"
            f"  ({r['steps']} steps, {r['episodes']} episodes, {r['wall_s']:.1f} s)"
        )
    print(
        f"ratio: {result['ratio_wall']:.0f}x per wall second, {result['ratio_cpu']:.0f}x per CPU "
        f"second (goal >= 500x; highway-env {result['highway_env']}, {result['cpus']} CPUs)"
    )


if __name__ == "__main__":
    main()
