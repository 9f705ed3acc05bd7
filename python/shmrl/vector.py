"""``make_vec``: n envs of one id stepped in Rust threads, as a Gymnasium ``VectorEnv``.

The batch is stepped by ``shmrl._native.VecEnv``: contiguous chunks of envs on scoped Rust
threads with the GIL released (``num_threads``, default: the CPU count, at most n), numpy arrays
in and out: obs ``(n, dim)`` float32, rewards float64, terminated and truncated bool.

Autoreset is Gymnasium's **next-step** mode (``AutoresetMode.NEXT_STEP``, the default of
Gymnasium's own vector envs): the step that ends an env's episode returns that episode's last
obs with ``terminated``/``truncated`` set; on the following ``step`` that env's action is ignored,
the env is reset (continuing its random stream, like ``reset()`` without a seed) and the step
returns the reset obs with reward 0, terminated and truncated False, and the reset's info.

Infos are Gymnasium's vector layout: ``infos["key"]`` an array over the envs and
``infos["_key"]`` the mask of the envs that reported it (``success`` and ``crashed`` always;
named values such as ``speed`` where the env gave them, 0.0 elsewhere).

Seeds: ``reset(seed=s)`` resets env i with seed ``s + i`` (a list gives one seed per env, None
entries continue that env's stream); ``reset()`` continues every stream. ``make_vec(..., seed=s)``
makes the first ``reset()`` act as ``reset(seed=s)``; with ``seed=None`` that first reset draws
a random base seed, so n envs never share an episode.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native
from .envs import check_seed, merge_config, space_from_native
from .registration import rust_id_of

__all__ = ["ShmrlVectorEnv", "make_vec"]


class ShmrlVectorEnv(VectorEnv):
    """n shmrl envs of one id, stepped in Rust threads (see the module docs)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        seed: int | None = None,
        num_threads: int | None = None,
        env_config: dict | None = None,
        **config,
    ):
        self.rust_id = rust_id_of(env_id)
        self.config = merge_config(self.rust_id, env_config, config)
        num_envs = int(num_envs)
        if num_envs < 1:
            raise ValueError(f"num_envs: value {num_envs}, expected an integer >= 1")
        self._native = _native.VecEnv(self.rust_id, num_envs, self.config, num_threads)
        self.num_envs = num_envs
        self.render_mode = None
        self.single_observation_space = space_from_native(self._native.observation_space())
        self.single_action_space = space_from_native(self._native.action_space())
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._discrete = isinstance(self.single_action_space, spaces.Discrete)
        self._action_dim = self._native.action_dim
        #: the step at which each env truncates itself
        self.max_episode_steps: int = self._native.max_episode_steps
        self.num_threads: int = self._native.num_threads
        if seed is not None:
            seed = check_seed(seed)
        self._first_seed = seed
        self._first_reset = True

    def _seeds(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(
                    f"seed: {len(seed)} seeds given, expected one per env ({self.num_envs})"
                )
            return [None if s is None else check_seed(s) for s in seed]
        base = check_seed(seed)
        return [check_seed(base + i) for i in range(self.num_envs)]

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ):
        """``(obs (n, dim) float32, infos)``; see the module docs for the seeds."""
        if seed is None and self._first_reset:
            seed = self._first_seed
            if seed is None:
                seed = int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> 1)
        self._first_reset = False
        seeds = self._seeds(seed)
        super().reset(seed=seed if isinstance(seed, int) else None)
        return self._native.reset(seeds)

    def step(self, actions):
        """``(obs, rewards, terminated, truncated, infos)``, arrays over the envs."""
        if self._discrete:
            actions = np.asarray(actions)
            if actions.size != self.num_envs:
                raise ValueError(
                    f"actions: shape {actions.shape}, expected ({self.num_envs},) action indices"
                )
            actions = actions.reshape(self.num_envs, 1).astype(np.float32)
        else:
            actions = np.ascontiguousarray(actions, dtype=np.float32)
            if actions.size != self.num_envs * self._action_dim:
                raise ValueError(
                    f"actions: shape {actions.shape}, expected ({self.num_envs}, {self._action_dim})"
                )
            actions = actions.reshape(self.num_envs, self._action_dim)
        return self._native.step(actions)

    def close_extras(self, **kwargs):
        pass


def make_vec(
    name: str,
    n: int,
    seed: int | None = None,
    *,
    num_threads: int | None = None,
    env_config: dict | None = None,
    **config,
) -> ShmrlVectorEnv:
    """n envs of ``name`` (a Gymnasium id such as ``"shmrl/Intersection-v0"`` or a Rust id such
    as ``"intersection"``), stepped in Rust threads; config keys as for ``gymnasium.make``.

    ``seed``: the first ``reset()`` resets env i with ``seed + i`` (None: a random base seed).
    """
    return ShmrlVectorEnv(
        name, n, seed=seed, num_threads=num_threads, env_config=env_config, **config
    )

