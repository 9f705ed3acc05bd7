"""Fly a shmrl HalfCheetah policy in Gymnasium's own HalfCheetah-v5 and say how it runs.

The checkpoint (`<prefix>.safetensors` + `<prefix>.json`, as `docs/results/*/policy/` holds
them) is read by hand (the safetensors layout: an 8-byte header length, a JSON header, the raw
little-endian tensors) and its actor is evaluated by a numpy forward pass (ReLU hidden layers,
tanh output), so nothing of shmrl's own runs: the return is an independent check of `shmrl eval`.
Per episode it prints the return, the distance run and the torso's pitch: a HalfCheetah policy
that has flipped onto its back (|pitch| > π/2 most of the time) runs upside down, a known local
optimum of this env, at a fraction of an upright gait's speed.

    .venv-bench/bin/python deploy/halfcheetah_gait.py docs/results/<experiment>/…/policy/seed1-last
"""

import argparse
import json
import struct

import gymnasium as gym
import numpy as np


def read_safetensors(path):
    blob = open(path, "rb").read()
    (header_len,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8 : 8 + header_len])
    start = 8 + header_len
    tensors = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if info["dtype"] != "F32":
            raise SystemExit(f"{path}: tensor {name} is {info['dtype']}; expected F32")
        lo, hi = info["data_offsets"]
        tensors[name] = np.frombuffer(blob[start + lo : start + hi], dtype="<f4").reshape(info["shape"])
    return tensors


def load_actor(prefix):
    for suffix in (".json", ".safetensors"):
        try:
            open(prefix + suffix, "rb").close()
        except OSError as e:
            raise SystemExit(f"{prefix}{suffix}: {e.strerror}; expected a checkpoint prefix (PREFIX.json + PREFIX.safetensors)")
    meta = json.load(open(prefix + ".json"))
    layout = meta.get("policy_layout", {})
    if layout.get("kind") != "tanh-mlp":
        raise SystemExit(f"{prefix}.json: policy_layout.kind is {layout.get('kind')!r}; expected 'tanh-mlp'")
    tensors = read_safetensors(prefix + ".safetensors")
    actor = meta.get("policy_prefix", "actor")
    layers = []
    for i in range(len(layout["layer_sizes"]) - 1):
        layers.append((tensors[f"{actor}.l{i}.weight"], tensors[f"{actor}.l{i}.bias"]))

    def act(obs):
        x = obs.astype(np.float32)
        for i, (w, b) in enumerate(layers):
            x = w @ x + b
            x = np.tanh(x) if i == len(layers) - 1 else np.maximum(x, 0.0)
        return x

    return act


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policies", nargs="+", help="checkpoint prefixes (without .safetensors/.json)")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=1000, help="first episode's reset seed")
    args = p.parse_args()
    env = gym.make("HalfCheetah-v5")
    print("| policy | episodes | return | distance (m) | torso pitch, mean (rad) | share of steps flipped (pitch beyond ±π/2) | gait |")
    print("|---|---:|---:|---:|---:|---:|---|")
    for prefix in args.policies:
        act = load_actor(prefix)
        returns, distances, pitches, flipped = [], [], [], []
        for k in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + k)
            total, pitch = 0.0, []
            while True:
                obs, reward, terminated, truncated, info = env.step(act(obs))
                total += reward
                pitch.append(obs[1])  # qpos[2], the torso's rotation about y (obs drops x)
                if terminated or truncated:
                    break
            pitch = np.array(pitch)
            returns.append(total)
            distances.append(info["x_position"])
            pitches.append(pitch.mean())
            flipped.append(np.mean(np.abs(pitch) > np.pi / 2))
        share = float(np.mean(flipped))
        print(
            f"| `{prefix}` | {args.episodes} | {np.mean(returns):.0f} | {np.mean(distances):.0f} | "
            f"{np.mean(pitches):+.2f} | {share:.2f} | {'flipped, on its back' if share > 0.5 else 'upright'} |"
        )


if __name__ == "__main__":
    main()
