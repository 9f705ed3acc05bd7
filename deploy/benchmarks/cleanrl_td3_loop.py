"""A single-process TD3 loop on HalfCheetah-v5 with CleanRL's structure and hyperparameters
(td3_continuous_action.py): the baseline of the end-to-end stage of `deploy/bench`.

One process (one PyTorch thread with --threads 1, PyTorch's default count with --threads 0, as
CleanRL runs): act (actor forward + N(0, 0.1) noise), env.step, store, then one TD3
update per env step once learning has started (batch 256, lr 3e-4, gamma 0.99, tau 0.005, policy
delay 2, target smoothing 0.2 clipped at 0.5, [256, 256] networks). Random actions fill the
buffer for --learning-starts steps; env steps per second are timed over the --learn-steps steps
after that. The replay buffer is a preallocated NumPy ring. With --autocast bf16 the updates'
forwards run under PyTorch's CPU autocast to bfloat16 (backward and Adam outside it, fp32
weights), as a PyTorch user would make the loop use a CPU's bf16 products. One JSON object goes
to stdout.
"""

import argparse
import contextlib
import json
import time

import gymnasium as gym
import numpy as np
import torch
from torch import nn


def mlp(sizes, tanh_output):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if tanh_output:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--learning-starts", type=int, default=5_000)
    p.add_argument("--learn-steps", type=int, default=5_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--threads", type=int, default=1,
                   help="PyTorch intra-op threads; 0 leaves PyTorch's default")
    p.add_argument("--autocast", choices=["off", "bf16"], default="off",
                   help="bf16: the updates' forwards under torch.autocast('cpu', bfloat16)")
    args = p.parse_args()

    def products():
        if args.autocast == "bf16":
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    if args.threads > 0:
        torch.set_num_threads(args.threads)
        torch.set_num_interop_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    env = gym.make("HalfCheetah-v5")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor = mlp([obs_dim, 256, 256, act_dim], True)
    qf1 = mlp([obs_dim + act_dim, 256, 256, 1], False)
    qf2 = mlp([obs_dim + act_dim, 256, 256, 1], False)
    actor_t, qf1_t, qf2_t = (mlp([obs_dim, 256, 256, act_dim], True),
                             mlp([obs_dim + act_dim, 256, 256, 1], False),
                             mlp([obs_dim + act_dim, 256, 256, 1], False))
    for t, o in ((actor_t, actor), (qf1_t, qf1), (qf2_t, qf2)):
        t.load_state_dict(o.state_dict())
    q_opt = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=3e-4)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)

    total = args.learning_starts + args.learn_steps
    cap = total
    b_obs = np.zeros((cap, obs_dim), np.float32)
    b_next = np.zeros((cap, obs_dim), np.float32)
    b_act = np.zeros((cap, act_dim), np.float32)
    b_rew = np.zeros(cap, np.float32)
    b_term = np.zeros(cap, np.float32)

    obs, _ = env.reset(seed=args.seed)
    wall0 = cpu0 = None
    for step in range(total):
        if step == args.learning_starts:
            wall0, cpu0 = time.perf_counter(), time.process_time()
        if step < args.learning_starts:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            action = np.clip(action + rng.normal(0.0, 0.1, act_dim), -1.0, 1.0).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        b_obs[step], b_act[step], b_rew[step] = obs, action, reward
        b_next[step], b_term[step] = next_obs, float(terminated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()

        if step >= args.learning_starts:
            idx = rng.integers(0, step + 1, 256)
            o, a = torch.from_numpy(b_obs[idx]), torch.from_numpy(b_act[idx])
            r, o2 = torch.from_numpy(b_rew[idx]), torch.from_numpy(b_next[idx])
            d = torch.from_numpy(b_term[idx])
            with torch.no_grad(), products():
                noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
                a2 = (actor_t(o2) + noise).clamp(-1.0, 1.0)
                x2 = torch.cat([o2, a2], 1)
                q_next = torch.minimum(qf1_t(x2), qf2_t(x2)).view(-1)
                y = r + 0.99 * (1.0 - d) * q_next
            x = torch.cat([o, a], 1)
            with products():
                q_loss = (((qf1(x).view(-1) - y) ** 2).mean()
                          + ((qf2(x).view(-1) - y) ** 2).mean())
            q_opt.zero_grad()
            q_loss.backward()
            q_opt.step()
            if step % 2 == 0:
                with products():
                    actor_loss = -qf1(torch.cat([o, actor(o)], 1)).mean()
                actor_opt.zero_grad()
                actor_loss.backward()
                actor_opt.step()
                with torch.no_grad():
                    for t, s in ((actor_t, actor), (qf1_t, qf1), (qf2_t, qf2)):
                        for tp, sp in zip(t.parameters(), s.parameters()):
                            tp.lerp_(sp, 0.005)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(json.dumps({
        "impl": f"pytorch {torch.__version__} + gymnasium {gym.__version__}, one process",
        "learning_starts": args.learning_starts,
        "learn_steps": args.learn_steps,
        "threads": torch.get_num_threads(),
        "autocast": args.autocast,
        "seconds": wall,
        "cpu_seconds": cpu,
        "steps_per_s": args.learn_steps / wall,
    }))


if __name__ == "__main__":
    main()
