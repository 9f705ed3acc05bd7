#!/usr/bin/env python3
"""Greedy rollouts of intersection checkpoints on the env settings they were trained with.

usage: deploy/rollout_as_trained.py LABEL STEM[,STEM...] [EPISODES] [SEED]

Reads the `[env]` section recorded in the first checkpoint's JSON and passes it to
`shmrl env rollout` as --set overrides. The binary starts from those settings on its own; spelling
them out keeps each row's command complete. Prints one tab-separated row: label, arrived
without a crash, crash, ended at the deadline, mean return, episodes. Several stems are played
as one ensemble (`--policy ensemble:…`, the greedy action of their mean Q-values; the binary
refuses members trained on other env settings). Seeds are `SeedUse::Rollout` of SEED (default
1): never used in training, periodic evaluation or the experiments' test episodes.
"""
import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def toml_value(value):
    """A TOML literal: inline tables, arrays, booleans, strings and numbers."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(value)


def env_overrides(env, prefix=""):
    for key, value in env.items():
        if key == "id" and not prefix:
            continue
        if isinstance(value, dict) and key != "features_range":
            yield from env_overrides(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}={toml_value(value)}"


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    label, stems = sys.argv[1], sys.argv[2].split(",")
    episodes = sys.argv[3] if len(sys.argv) > 3 else "1000"
    seed = sys.argv[4] if len(sys.argv) > 4 else "1"
    meta = json.loads(pathlib.Path(stems[0] + ".json").read_text())
    env = meta["topology"]["env"]
    sets = [arg for o in env_overrides(env) for arg in ("--set", o)]
    policy = stems[0] if len(stems) == 1 else "ensemble:" + ",".join(stems)
    command = [str(ROOT / "target/release/shmrl"), "env", "rollout", "--env", env["id"],
               "--policy", policy, "--episodes", episodes, "--seed", seed] + sets
    out = subprocess.run(command, capture_output=True, text=True)
    if out.returncode:
        sys.exit(f"{label}: {out.stderr.strip().splitlines()[0]}")
    d = json.loads(out.stdout)
    print(f"{label}\t{d['arrived_without_crash_rate']:.3f}\t{d['crash_rate']:.3f}\t"
          f"{d['timeout_rate']:.3f}\t{d['mean_return']:.2f}\t{d['episodes']}")


if __name__ == "__main__":
    main()
