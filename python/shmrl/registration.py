"""The Gymnasium ids of the shmrl envs and their registration (done by ``import shmrl``)."""

from __future__ import annotations

import gymnasium

from . import _native

#: Gymnasium id → (Rust env id, entry point)
GYM_IDS: dict[str, tuple[str, str]] = {
    "shmrl/Quadrotor-v0": ("quadrotor", "shmrl.envs:QuadrotorEnv"),
    "shmrl/QuadrotorLqr-v0": ("quadrotor-lqr", "shmrl.envs:QuadrotorLqrEnv"),
    "shmrl/Intersection-v0": ("intersection", "shmrl.envs:IntersectionEnv"),
    "shmrl/HalfCheetah-v5": ("half-cheetah", "shmrl.envs:HalfCheetahEnv"),
}


def rust_id_of(name: str) -> str:
    """The Rust env id of a Gymnasium id (``"shmrl/Intersection-v0"``) or of a Rust id itself."""
    if name in GYM_IDS:
        return GYM_IDS[name][0]
    rust_ids = list(_native.env_ids())
    if name in rust_ids:
        return name
    known = ", ".join(repr(n) for n in [*GYM_IDS, *rust_ids])
    raise ValueError(f"unknown env {name!r}; expected one of {known}")


def register_envs() -> None:
    """Registers every id once. No ``max_episode_steps``: the envs truncate themselves, and a
    TimeLimit on top would mark as truncated a last step the env reports as terminated."""
    for gym_id, (_, entry_point) in GYM_IDS.items():
        if gym_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=gym_id,
            entry_point=entry_point,
            max_episode_steps=None,
            nondeterministic=False,
        )
