"""The Gymnasium env classes: one per shmrl env, each a thin shell around ``shmrl._native.Env``.

Config keys are the keys of the env's TOML ``[env]`` table (``docs/envs.md``), given as keyword
arguments; sub-tables are dicts (``observation={"vehicles_count": 10}``). ``None`` leaves a key at
its default. A config error raises ``ValueError`` with the env's own message, which names the
field, the value and what was expected.

Seeding follows the Rust env exactly: ``reset(seed=s)`` is the Rust ``reset(Some(s))`` (same
seed, same episode, bit for bit); ``reset()`` is ``reset(None)`` and continues the env's random
stream. A new env has been reset once with seed 0, so the first unseeded ``reset()`` is the
second episode of seed 0's stream.

The envs truncate themselves at ``max_episode_steps`` (``truncated=True`` exactly where the Rust
``Step`` says so); they are registered without Gymnasium's ``TimeLimit``. Note that
``gymnasium.make(..., max_episode_steps=N)`` is Gymnasium's own argument (it adds a TimeLimit);
to change the env's own limit pass ``env_config={"max_episode_steps": N}``.
"""

from __future__ import annotations

import operator
import os
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from . import _native

__all__ = [
    "ShmrlEnv",
    "QuadrotorEnv",
    "QuadrotorLqrEnv",
    "IntersectionEnv",
    "HalfCheetahEnv",
    "space_from_native",
    "merge_config",
]


def space_from_native(space: tuple) -> spaces.Space:
    """A Gymnasium space from the native ``("box", low, high)`` / ``("discrete", n)``."""
    if space[0] == "box":
        _, low, high = space
        return spaces.Box(low=low, high=high, shape=low.shape, dtype=np.float32)
    if space[0] == "discrete":
        return spaces.Discrete(space[1])
    raise ValueError(f"unknown space {space!r}")


def check_seed(seed: Any) -> int:
    """A reset seed as the Rust env takes it: an integer in [0, 2^64)."""
    try:
        value = operator.index(seed)
    except TypeError:
        raise ValueError(f"seed: value {seed!r}, expected a non-negative integer") from None
    if not 0 <= value < 2**64:
        raise ValueError(f"seed: value {value}, expected a non-negative integer below 2^64")
    return value


def _half_cheetah_model() -> str | None:
    """Gymnasium's ``half_cheetah.xml`` beside the installed gymnasium, if it is there."""
    path = os.path.join(
        os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", "half_cheetah.xml"
    )
    return path if os.path.isfile(path) else None


def merge_config(rust_id: str, env_config: dict | None, config: dict) -> dict:
    """The config dict handed to Rust: ``env_config`` overridden by the keyword arguments.

    For half-cheetah without ``model_path`` and without ``$SHMRL_HALF_CHEETAH_XML``, the model is
    gymnasium's own ``half_cheetah.xml`` (the file the Rust env would find in the project venv).
    """
    merged = dict(env_config or {})
    merged.update(config)
    if (
        rust_id == "half-cheetah"
        and merged.get("model_path") is None
        and not os.environ.get("SHMRL_HALF_CHEETAH_XML")
    ):
        model = _half_cheetah_model()
        if model is not None:
            merged["model_path"] = model
    return merged


class ShmrlEnv(gymnasium.Env):
    """A shmrl env (Rust) as a Gymnasium env. Subclasses set ``rust_id``."""

    metadata = {"render_modes": []}
    rust_id: str = ""

    def __init__(self, render_mode: str | None = None, env_config: dict | None = None, **config):
        if render_mode is not None:
            raise ValueError(f"render_mode: value {render_mode!r}, expected None (no rendering)")
        self.render_mode = None
        self.config = merge_config(self.rust_id, env_config, config)
        self._native = _native.Env(self.rust_id, self.config)
        self.observation_space = space_from_native(self._native.observation_space())
        self.action_space = space_from_native(self._native.action_space())
        self._discrete = isinstance(self.action_space, spaces.Discrete)
        self._action_dim = self._native.action_dim
        #: the step at which the env truncates itself
        self.max_episode_steps: int = self._native.max_episode_steps
        #: names of the discrete actions by index (empty for continuous actions)
        self.action_names: tuple[str, ...] = tuple(self._native.action_names)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``(obs float32, info)``; ``seed`` re-seeds the Rust env, None continues its stream.

        ``options`` is accepted and ignored.
        """
        if seed is not None:
            seed = check_seed(seed)
        super().reset(seed=seed)
        return self._native.reset(seed)

    def step(self, action):
        """``(obs float32, reward float, terminated bool, truncated bool, info dict)``."""
        if self._discrete:
            return self._native.step_discrete(_discrete_action(action))
        action = np.ascontiguousarray(action, dtype=np.float32).reshape(-1)
        return self._native.step(action)

    def state(self) -> list[float]:
        """The full simulator state (the Rust ``Env::state``)."""
        return self._native.state()

    def render(self):
        return None

    def close(self):
        pass



def _discrete_action(action) -> int:
    try:
        return operator.index(action)
    except TypeError:
        pass
    array = np.asarray(action)
    if array.size == 1:
        value = array.reshape(()).item()
        if isinstance(value, (int, np.integer)) or float(value).is_integer():
            return int(value)
    raise ValueError(f"action: value {action!r}, expected an integer index")


class QuadrotorEnv(ShmrlEnv):
    """``quadrotor``: the 2-D quadrotor, actions in [-1, 1]^2 (thrust, torque)."""

    rust_id = "quadrotor"


class QuadrotorLqrEnv(ShmrlEnv):
    """``quadrotor-lqr``: the quadrotor under an LQR attitude loop, one action."""

    rust_id = "quadrotor-lqr"


class IntersectionEnv(ShmrlEnv):
    """``intersection``: highway-env 1.12.1's intersection-v0, ported; Discrete actions."""

    rust_id = "intersection"


class HalfCheetahEnv(ShmrlEnv):
    """``half-cheetah``: Gymnasium's HalfCheetah-v5 on MuJoCo (mujoco-rs)."""

    rust_id = "half-cheetah"
