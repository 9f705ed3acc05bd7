"""DDPG / TD3 updates per second in PyTorch: the baseline of `deploy/bench learner`.

The same update as shmrl's learner (learner/src/algorithms/{ddpg,td3}.rs), written the way one
writes it in PyTorch:
- actor: Linear layers with ReLU between them and a tanh head; the last layer drawn from
  U(+-3e-3) (DDPG paper), the others torch's nn.Linear default;
- critic: one MLP over [obs, action] -> 1 (ReLU, identity output);
- targets start as exact copies; Adam (torch.optim.Adam defaults, lr 1e-3) per net;
- DDPG: y = r + gamma (1 - terminated) Q'(s', mu'(s')); critic loss mean(w (Q - y)^2); actor
  loss -mean Q(s, mu(s)) with the critic frozen; Polyak tau 0.005 on both targets each update;
- TD3: twin critics, target smoothing a' = clamp(mu'(s') + clamp(N(0, 0.2^2), +-0.5), +-1),
  y from min(Q1', Q2'), both critics stepped on qf1_loss + qf2_loss; actor (Q1 frozen) and
  Polyak on all three targets every policy_delay = 2 updates;
- each update reads back the same metrics as the Rust learner (loss values, mean Q, |TD| per row).

Random batches are pre-generated; warm-up updates are not timed; torch.set_num_threads(1).
One JSON object goes to stdout.
"""

import argparse
import json
import time

import torch
from torch import nn


def mlp(sizes, tanh_output, output_init=None):
    layers = []
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        lin = nn.Linear(fan_in, fan_out)
        last = i == len(sizes) - 2
        if last and output_init is not None:
            nn.init.uniform_(lin.weight, -output_init, output_init)
            nn.init.uniform_(lin.bias, -output_init, output_init)
        layers.append(lin)
        if not last:
            layers.append(nn.ReLU())
    if tanh_output:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class Critic(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden):
        super().__init__()
        self.net = mlp([obs_dim + act_dim, *hidden, 1], tanh_output=False)

    def forward(self, obs, act):
        return self.net(torch.cat([obs, act], 1)).squeeze(-1)


def copy_of(net):
    import copy

    target = copy.deepcopy(net)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


def polyak(target, online, tau):
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.lerp_(o, tau)


def set_frozen(net, frozen):
    for p in net.parameters():
        p.requires_grad_(not frozen)


class Ddpg:
    def __init__(self, obs_dim, act_dim, actor_hidden, critic_hidden, lr, gamma, tau):
        self.actor = mlp([obs_dim, *actor_hidden, act_dim], True, 3e-3)
        self.actor_target = copy_of(self.actor)
        self.critic = Critic(obs_dim, act_dim, critic_hidden)
        self.critic_target = copy_of(self.critic)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr)
        self.gamma, self.tau = gamma, tau

    def update(self, b):
        with torch.no_grad():
            y = self.critic_target(b["next_obs"], self.actor_target(b["next_obs"]))
            y = b["rewards"] + self.gamma * (1.0 - b["terminated"]) * y
        q = self.critic(b["obs"], b["actions"])
        td = q - y
        critic_loss = (td.square() * b["weights"]).mean()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        set_frozen(self.critic, True)
        actor_loss = -self.critic(b["obs"], self.actor(b["obs"])).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        set_frozen(self.critic, False)

        polyak(self.actor_target, self.actor, self.tau)
        polyak(self.critic_target, self.critic, self.tau)

        with torch.no_grad():
            td_errors = td.abs().tolist()
            metrics = (critic_loss.item(), q.mean().item(), actor_loss.item())
        return metrics, td_errors


class Td3:
    def __init__(self, obs_dim, act_dim, actor_hidden, critic_hidden, lr, gamma, tau,
                 policy_delay=2, target_noise=0.2, target_noise_clip=0.5):
        self.actor = mlp([obs_dim, *actor_hidden, act_dim], True, 3e-3)
        self.actor_target = copy_of(self.actor)
        self.critic1 = Critic(obs_dim, act_dim, critic_hidden)
        self.critic2 = Critic(obs_dim, act_dim, critic_hidden)
        self.critic1_target = copy_of(self.critic1)
        self.critic2_target = copy_of(self.critic2)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.critic_opt = torch.optim.Adam(
            list(self.critic1.parameters()) + list(self.critic2.parameters()), lr=lr
        )
        self.gamma, self.tau = gamma, tau
        self.policy_delay = policy_delay
        self.noise, self.noise_clip = target_noise, target_noise_clip
        self.updates = 0

    def update(self, b):
        self.updates += 1
        with torch.no_grad():
            mu = self.actor_target(b["next_obs"])
            eps = (torch.randn_like(mu) * self.noise).clamp(-self.noise_clip, self.noise_clip)
            next_actions = (mu + eps).clamp(-1.0, 1.0)
            q1_t = self.critic1_target(b["next_obs"], next_actions)
            q2_t = self.critic2_target(b["next_obs"], next_actions)
            y = b["rewards"] + self.gamma * (1.0 - b["terminated"]) * torch.minimum(q1_t, q2_t)
        q1 = self.critic1(b["obs"], b["actions"])
        q2 = self.critic2(b["obs"], b["actions"])
        td1 = q1 - y
        td2 = q2 - y
        qf1_loss = (td1.square() * b["weights"]).mean()
        qf2_loss = (td2.square() * b["weights"]).mean()
        self.critic_opt.zero_grad()
        (qf1_loss + qf2_loss).backward()
        self.critic_opt.step()

        actor_loss = None
        if self.updates % self.policy_delay == 0:
            set_frozen(self.critic1, True)
            actor_loss = -self.critic1(b["obs"], self.actor(b["obs"])).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            set_frozen(self.critic1, False)
            polyak(self.actor_target, self.actor, self.tau)
            polyak(self.critic1_target, self.critic1, self.tau)
            polyak(self.critic2_target, self.critic2, self.tau)

        with torch.no_grad():
            td_errors = td1.abs().tolist()
            metrics = [qf1_loss.item(), qf2_loss.item(), q1.mean().item(), q2.mean().item()]
            if actor_loss is not None:
                metrics.append(actor_loss.item())
        return metrics, td_errors


def random_batches(n, batch, obs_dim, act_dim, gen):
    out = []
    for _ in range(n):
        out.append(
            {
                "obs": torch.randn(batch, obs_dim, generator=gen, device="cpu"),
                "actions": torch.rand(batch, act_dim, generator=gen, device="cpu") * 2 - 1,
                "rewards": torch.randn(batch, generator=gen, device="cpu"),
                "next_obs": torch.randn(batch, obs_dim, generator=gen, device="cpu"),
                "terminated": (torch.rand(batch, generator=gen, device="cpu") < 0.02).float(),
                "weights": torch.ones(batch, device="cpu"),
            }
        )
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", choices=["ddpg", "td3"], required=True)
    p.add_argument("--obs", type=int, required=True)
    p.add_argument("--act", type=int, required=True)
    p.add_argument("--hidden", default="256,256", help="actor and critic hidden sizes")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--batches", type=int, default=16, help="pre-generated batches, cycled")
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (deploy/gpu-check)")
    args = p.parse_args()
    device = torch.device(args.device)

    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(args.seed)
    hidden = [int(h) for h in args.hidden.split(",")]
    cls = Ddpg if args.algo == "ddpg" else Td3
    # Built under the device's context only: a default device set for the whole run would
    # route every later op through a dispatch mode and slow the timed loop.
    with device:
        algo = cls(args.obs, args.act, hidden, hidden, lr=1e-3, gamma=0.99, tau=0.005)
    gen = torch.Generator().manual_seed(args.seed + 1)
    batches = random_batches(args.batches, args.batch, args.obs, args.act, gen)
    # Made on the CPU from the CPU generator, so both devices train on the same numbers; each
    # update's .tolist() and .item() read-backs synchronise a CUDA device, as the tch side's do.
    batches = [{k: v.to(device) for k, v in b.items()} for b in batches]

    for i in range(args.warmup):
        algo.update(batches[i % len(batches)])
    updates = 0
    wall0, cpu0 = time.perf_counter(), time.process_time()
    while True:
        algo.update(batches[updates % len(batches)])
        updates += 1
        if time.perf_counter() - wall0 >= args.seconds and updates >= 10:
            break
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(
        json.dumps(
            {
                "impl": "pytorch " + torch.__version__,
                "algo": args.algo,
                "obs": args.obs,
                "act": args.act,
                "hidden": hidden,
                "batch": args.batch,
                "threads": torch.get_num_threads(),
                "device": args.device,
                "updates": updates,
                "seconds": wall,
                "cpu_seconds": cpu,
                "updates_per_s": updates / wall,
                "updates_per_cpu_s": updates / cpu if cpu > 0 else None,
            }
        )
    )


if __name__ == "__main__":
    main()
