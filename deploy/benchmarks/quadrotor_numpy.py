"""Step rate of the 2-D quadrotor written in numpy: the baseline of `deploy/bench env`.

`--env quadrotor-lqr` is the notebook's step function (reference/quadrotor.md) as the notebook
wrote it. The notebook rebuilds the closed loop on every step: K from the action, A_cl = A - B K,
and N = (C (-A_cl)^-1 B)^-1 with two np.linalg.inv calls. That per-step matrix work is the
notebook's cost, so it is timed here on purpose (the Rust env keeps the matrices of the last
gain and recomputes them only when the action changes).

`--env quadrotor` is the thrust/torque task (nonlinear planar dynamics, explicit Euler) written
in the same numpy style, for the Rust `quadrotor` env's step rate.

Both: fixed action, terminal checks and the reward after the update, reset (numpy normal draws)
when an episode ends. Steps run in rounds of `--steps` until `--min-seconds` have passed; one
JSON object goes to stdout.
"""

import argparse
import json
import time

import numpy as np

G = 9.8
IXX = 4.856e-3
TS = 0.01
EPS = 0.1
FLY_OFF = 100.0
MAX_SPEED = 10.0
MAX_TILT = 1.0
MAX_STEPS = 500
TARGET = np.array([0.0, 10.0, 0.0])

K0 = np.array(
    [
        [-0.1171, -0.147, 1.5507, -0.2707, -0.1263, 0.2099],
        [-0.0031e-3, -0.0013e-3, 0.1065e-3, -0.0103e-3, -8.4749e-7, 0.0424e-3],
    ]
)


class Quadrotor2D:
    def __init__(self, env_id, seed):
        self.env_id = env_id
        self.m = 20.0 if env_id == "quadrotor-lqr" else 0.468
        self.rng = np.random.default_rng(seed)
        self.A = np.zeros((6, 6))
        self.A[0, 3] = self.A[1, 4] = self.A[2, 5] = 1.0
        self.A[3, 2] = -G
        self.B = np.zeros((6, 2))
        self.B[4, 0] = -1.0 / self.m
        self.B[5, 1] = 1.0 / IXX
        self.C = np.zeros((2, 6))
        self.C[0, 0] = self.C[1, 1] = 1.0
        self.thrust_max = 2.0 * self.m * G
        self.torque_max = 2.0 * 0.5 * IXX / 0.1**2
        self.reset()

    def reset(self):
        y = self.rng.normal(0.0, 1.0)
        z = self.rng.normal(10.0, 1.0)
        phi = self.rng.normal(0.0, 0.01)
        self.state = np.array([y, z, phi, 0.0, 0.0, 0.0, *TARGET])
        self.steps = 0
        return self.state.copy()

    def _lqr_update(self, action):
        a0 = 1000.0 + 500.0 * float(np.clip(action[0], -1.0, 1.0))
        # The notebook's per-step closed loop (see the module docstring): K, A_cl and N, with
        # both inverses, recomputed on every call.
        K = a0 * K0
        A_cl = self.A - self.B @ K
        N = np.linalg.inv(self.C @ np.linalg.inv(-A_cl) @ self.B)
        x = self.state[:6]
        ref = self.state[6:8]
        x_dot = A_cl @ x + self.B @ N @ ref
        self.state[:6] = x + TS * x_dot

    def _thrust_torque_update(self, action):
        a = np.clip(action, -1.0, 1.0)
        thrust = (a[0] + 1.0) / 2.0 * self.thrust_max
        torque = a[1] * self.torque_max
        y, z, phi, vy, vz, omega = self.state[:6]
        ay = -(thrust / self.m) * np.sin(phi)
        az = (thrust / self.m) * np.cos(phi) - G
        alpha = torque / IXX
        self.state[:6] = [
            y + TS * vy,
            z + TS * vz,
            phi + TS * omega,
            vy + TS * ay,
            vz + TS * az,
            omega + TS * alpha,
        ]

    def step(self, action):
        if self.env_id == "quadrotor-lqr":
            self._lqr_update(action)
        else:
            self._thrust_torque_update(action)
        self.steps += 1
        y, z, phi, vy, vz = self.state[:5]
        y_t, z_t = self.state[6], self.state[7]
        dist = np.sqrt((y - y_t) ** 2 + (z - z_t) ** 2)
        success = abs(y - y_t) <= EPS and abs(z - z_t) <= EPS
        failure = not success and (
            dist > FLY_OFF or z <= 0.0 or abs(phi) > MAX_TILT or abs(vy) > MAX_SPEED or abs(vz) > MAX_SPEED
        )
        reward = 1.0 - (dist / 100.0) ** 0.4
        if failure:
            reward = -50.0
        elif not success:
            reward -= 0.25
        reward -= 1.0  # the "shifted" preset, the Rust env's default
        terminated = success or failure
        truncated = not terminated and self.steps >= MAX_STEPS
        return self.state.copy(), reward, terminated, truncated


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", choices=["quadrotor-lqr", "quadrotor"], default="quadrotor-lqr")
    p.add_argument("--steps", type=int, default=20_000, help="steps per round")
    p.add_argument("--min-seconds", type=float, default=2.0)
    p.add_argument("--action", default="0", help="fixed action, comma-separated")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    action = np.array([float(v) for v in args.action.split(",")])
    env = Quadrotor2D(args.env, args.seed)
    # warm-up: imports, first-call costs
    for _ in range(min(1000, args.steps)):
        _, _, term, trunc = env.step(action)
        if term or trunc:
            env.reset()
    env.reset()
    steps = episodes = 0
    wall0, cpu0 = time.perf_counter(), time.process_time()
    while True:
        for _ in range(args.steps):
            _, _, term, trunc = env.step(action)
            if term or trunc:
                env.reset()
                episodes += 1
        steps += args.steps
        if time.perf_counter() - wall0 >= args.min_seconds:
            break
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(
        json.dumps(
            {
                "env": args.env,
                "impl": "numpy " + np.__version__,
                "steps": steps,
                "episodes": episodes,
                "seconds": wall,
                "cpu_seconds": cpu,
                "steps_per_s": steps / wall,
                "steps_per_cpu_s": steps / cpu if cpu > 0 else None,
            }
        )
    )


if __name__ == "__main__":
    main()
