"""shmrl's envs in Python: the Rust envs of ``shmrl-envs`` as Gymnasium envs.

``import shmrl`` registers ``shmrl/Quadrotor-v0``, ``shmrl/QuadrotorLqr-v0``,
``shmrl/Intersection-v0`` and ``shmrl/HalfCheetah-v5``; keyword arguments of ``gymnasium.make``
are the env's config keys (the TOML ``[env]`` table, sub-tables as dicts)::

    import gymnasium, shmrl
    env = gymnasium.make("shmrl/Intersection-v0", preset="tutorial")
    obs, info = env.reset(seed=3)

``shmrl.make_vec(name, n, seed=None, **config)`` steps n envs in Rust threads (see
``shmrl.vector``).
"""

from . import _native
from .envs import (
    HalfCheetahEnv,
    IntersectionEnv,
    QuadrotorEnv,
    QuadrotorLqrEnv,
    ShmrlEnv,
)
from .registration import GYM_IDS, register_envs, rust_id_of
from .vector import ShmrlVectorEnv, make_vec

__version__ = "0.1.0"


def env_ids() -> list[str]:
    """The Rust env ids (``shmrl_envs::env_ids()``)."""
    return list(_native.env_ids())


register_envs()

__all__ = [
    "GYM_IDS",
    "HalfCheetahEnv",
    "IntersectionEnv",
    "QuadrotorEnv",
    "QuadrotorLqrEnv",
    "ShmrlEnv",
    "ShmrlVectorEnv",
    "env_ids",
    "make_vec",
    "rust_id_of",
]
