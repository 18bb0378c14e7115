"""MuJoCo Playground backend (JAX): a batch of Playground envs as a VecEnv of the tensor-step protocol.

Observations, rewards and flags go from JAX to torch through DLPack (zero-copy on the same
device) and actions back the same way. The auto-reset is done here, inside one jitted step:
upstream Playground's training wrapper replaces the final observation of a finished episode by
the reset one, and FastTD3 must bootstrap truncated episodes from the true final observation.

Playground's locomotion tasks (T1/G1 humanoids, Go1...) download robot files from the internet on
first use; its 25 dm_control-suite tasks (``CheetahRun``, ``WalkerWalk``...) work offline.
"""

import difflib
import functools
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_fasttd3.common.type_aliases import TensorObs
from sb3_fasttd3.common.vec_env import TensorVecEnv

INSTALL_HINT = "MuJoCo Playground is not installed: pip install 'sb3-fasttd3[playground]' (PyPI package 'playground', JAX)"


def _import_playground():
    try:
        import jax
        from mujoco_playground import registry
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error
    return jax, registry


class PlaygroundVecEnv(TensorVecEnv):
    """
    ``n_envs`` copies of a MuJoCo Playground env stepped as one jitted JAX function.

    Each step: ``env.step`` for every env, a time limit of ``episode_length`` steps (truncation;
    terminations come from the env's ``done``), then finished envs are reset with fresh random
    keys (under ``lax.cond``: no reset work on steps where no episode ended) while their final
    observations are returned separately. Domain randomisation is applied when the Playground
    registry has a randomiser for the task.

    :param env_name: Playground task name, e.g. ``"CheetahRun"`` or ``"T1JoystickFlatTerrain"``
    :param n_envs: Number of envs in the batch
    :param seed: Seed of the JAX random keys (resets and domain randomisation)
    :param device: Torch device of the returned tensors (the JAX arrays' device)
    :param config_overrides: Overrides of the task's default config; on CPU use ``{"impl": "jax"}``
        (the default Warp implementation was 4-16x slower on CPUs)
    :param episode_length: Time limit in steps (default: the task config's ``episode_length``)
    :param domain_randomization: Use the registry's domain randomiser when the task has one
    """

    def __init__(
        self,
        env_name: str,
        n_envs: int = 1024,
        seed: int = 0,
        device: th.device | str = "cpu",
        config_overrides: dict[str, Any] | None = None,
        episode_length: int | None = None,
        domain_randomization: bool = True,
    ):
        jax, registry = _import_playground()
        if env_name not in registry.ALL_ENVS:
            matches = difflib.get_close_matches(env_name, list(registry.ALL_ENVS), n=5, cutoff=0.4)
            raise ValueError(f"Unknown MuJoCo Playground task {env_name!r}; close matches: {matches or 'none'}")
        overrides = {"impl": "jax"} if config_overrides is None else config_overrides
        config = registry.get_default_config(env_name)
        config.update(overrides)
        self.env_name = env_name
        self.episode_length = int(episode_length or config.episode_length)
        self._jax = jax
        env = registry.load(env_name, config=config)
        super().__init__(n_envs, self._observation_space(env.observation_size), self._action_space(env.action_size), device)

        self._key = jax.random.PRNGKey(seed)
        randomizer = registry.get_domain_randomizer(env_name) if domain_randomization else None
        if randomizer is not None:
            from mujoco_playground._src.wrapper import BraxDomainRandomizationVmapWrapper

            self._key, randomization_key = jax.random.split(self._key)
            batched = BraxDomainRandomizationVmapWrapper(
                env, functools.partial(randomizer, rng=jax.random.split(randomization_key, n_envs))
            )
            reset, step = batched.reset, batched.step
        else:
            reset, step = jax.vmap(env.reset), jax.vmap(env.step)
        self._env_step = jax.jit(step)
        self._reset_fn = jax.jit(functools.partial(self._reset_batch, reset, n_envs))
        self._step_fn = jax.jit(functools.partial(self._step_batch, reset, step, n_envs, self.episode_length))
        self._state: Any = None
        self._steps: Any = None

    @staticmethod
    def _observation_space(size: Any) -> spaces.Space:
        if isinstance(size, dict):
            return spaces.Dict(
                {key: spaces.Box(-np.inf, np.inf, tuple(np.atleast_1d(shape)), np.float32) for key, shape in size.items()}
            )
        return spaces.Box(-np.inf, np.inf, (int(size),), np.float32)

    @staticmethod
    def _action_space(size: int) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (int(size),), np.float32)

    @staticmethod
    def _reset_batch(reset, n_envs, key):
        import jax
        import jax.numpy as jnp

        state = reset(jax.random.split(key, n_envs))
        # Strong dtypes, as step() returns them: otherwise the first step would be compiled twice
        state = jax.tree_util.tree_map(lambda x: jax.lax.convert_element_type(x, x.dtype), state)
        return state, jnp.zeros(n_envs, dtype=jnp.int32)

    @staticmethod
    def _step_batch(reset, step, n_envs, episode_length, state, steps, actions, key):
        import jax
        import jax.numpy as jnp

        next_state = step(state, actions)
        steps = steps + 1
        terminated = next_state.done > 0.5
        truncated = (steps >= episode_length) & ~terminated
        ended = terminated | truncated
        final_obs, rewards = next_state.obs, next_state.reward

        def reset_ended(current):
            fresh = reset(jax.random.split(key, n_envs))

            def select(new, old):
                return jnp.where(ended.reshape(ended.shape + (1,) * (old.ndim - 1)), new, old)

            return jax.tree_util.tree_map(select, fresh, current)

        next_state = jax.lax.cond(ended.any(), reset_ended, lambda current: current, next_state)
        steps = jnp.where(ended, 0, steps)
        return next_state, steps, next_state.obs, rewards, terminated, truncated, final_obs

    def step_without_reset(self, state: Any, actions: Any) -> Any:
        """The batched Playground step alone (no time limit, no reset), e.g. to check the auto-reset against."""
        return self._env_step(state, actions)

    def _to_torch(self, value: Any) -> TensorObs:
        if isinstance(value, dict):
            return {key: self._to_torch(item) for key, item in value.items()}  # type: ignore[misc]
        return th.utils.dlpack.from_dlpack(value).to(self.tensor_device)

    def _reset_tensors(self, seed: int | None) -> TensorObs:
        if seed is not None:
            self._key = self._jax.random.PRNGKey(seed)
        self._key, key = self._jax.random.split(self._key)
        self._state, self._steps = self._reset_fn(key)
        return self._to_torch(self._state.obs)

    def _step_tensors(self, actions: th.Tensor) -> tuple[TensorObs, th.Tensor, th.Tensor, th.Tensor, TensorObs]:
        assert self._state is not None, "reset() must be called before step()"
        jax_actions = self._jax.dlpack.from_dlpack(actions.detach().float().contiguous())
        self._key, key = self._jax.random.split(self._key)
        self._state, self._steps, obs, rewards, terminated, truncated, final_obs = self._step_fn(
            self._state, self._steps, jax_actions, key
        )
        return (
            self._to_torch(obs),
            self._to_torch(rewards).float(),
            self._to_torch(terminated).bool(),
            self._to_torch(truncated).bool(),
            self._to_torch(final_obs),
        )


def make_playground_env(env_name: str, n_envs: int = 1024, seed: int = 0, **kwargs: Any) -> PlaygroundVecEnv:
    """
    Make a batch of MuJoCo Playground envs as a VecEnv for FastTD3 (the arguments of :class:`PlaygroundVecEnv`).

    :raises ImportError: If Playground (or JAX) is not installed, naming the extra to install
    :raises ValueError: For an unknown task, listing the close matches
    """
    return PlaygroundVecEnv(env_name, n_envs, seed, **kwargs)
