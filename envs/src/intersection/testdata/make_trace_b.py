"""Writes trace_b.json: highway-env 1.12.1 intersection-v0 episodes with traffic, for the port's
test `trace_b_with_traffic_matches_highway_env`.

For each seed: the state right after `reset(seed=...)` (in the layout of the Rust env's
`state()`), uniform random actions, and after each step the position, heading, speed and crash
flag of every vehicle (before the leaving cars are cleared), the reward and the flags. Spawning
after steps is off (`spawn_probability = 0`), so no random draw happens during the episode.

Usage: python make_trace_b.py [EPISODES] > trace_b.json   (needs highway-env==1.12.1)"""

import json
import sys

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
from highway_env.vehicle.controller import MDPVehicle


def lane_ids(network):
    ids = {}
    for origin, tos in network.graph.items():
        for destination in tos:
            ids[(origin, destination)] = len(ids)
    return ids


def vehicle_state(v, ids):
    ego = isinstance(v, MDPVehicle)
    impact = v.impact
    route = [ids[(r[0], r[1])] for r in (v.route or [])]
    head = 0.0
    if not route:  # used up: the prediction falls back on the current lane
        route, head = [ids[v.lane_index[:2]]], 1.0
    record = [
        v.position[0], v.position[1], v.heading, v.speed, v.target_speed,
        v.action["steering"], v.action["acceleration"], v.crashed,
        impact is not None,
        impact[0] if impact is not None else 0.0,
        impact[1] if impact is not None else 0.0,
        0.0 if ego else 1.0,
        v.speed_index if ego else v.DELTA,
        getattr(v, "is_yielding", False),
        ids[v.target_lane_index[:2]], len(route), head,
    ]
    record += route + [-1] * (6 - len(route))
    return [float(x) for x in record]


def main() -> None:
    episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 12
    env = gym.make("intersection-v0", config={"spawn_probability": 0.0})
    u = env.unwrapped
    out = []
    for seed in range(episodes):
        env.reset(seed=seed)
        ids = lane_ids(u.road.network)
        vehicles = u.road.vehicles
        state = [float(u.road.steps), float(len(vehicles)), float(vehicles.index(u.vehicle))]
        for v in vehicles:
            state += vehicle_state(v, ids)
        rng = np.random.default_rng(1000 + seed)
        actions, steps = [], []
        for _ in range(u.config["duration"]):
            a = int(rng.integers(3))
            actions.append(a)
            # AbstractEnv.step with the per-step record taken before IntersectionEnv's clearing
            u.time += 1
            u._simulate(a)
            reward = u._reward(a)
            terminated, truncated = u._is_terminated(), u._is_truncated()
            steps.append({
                "vehicles": [[round(float(x), 7) for x in (*v.position, v.heading, v.speed, v.crashed)] for v in u.road.vehicles],
                "reward": round(float(reward), 7),
                "terminated": bool(terminated),
                "truncated": bool(truncated),
            })
            u._clear_vehicles()
            if terminated or truncated:
                break
        out.append({"seed": seed, "state": state, "actions": actions, "steps": steps})
    json.dump({"source": "highway-env 1.12.1 intersection-v0, spawn_probability 0", "episodes": out}, sys.stdout)


if __name__ == "__main__":
    main()
