"""A replay buffer that lives on the training device, laid out per env, with n-step returns
computed at sample time."""

import warnings
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim

from sb3_fasttd3.common.type_aliases import BOX_KEY, TensorObs
from sb3_fasttd3.common.utils import to_device
from sb3_fasttd3.common.vec_env import truncation_flags

try:
    import psutil
except ImportError:  # pragma: no cover - psutil is a dependency, this is only a fallback
    psutil = None


class DeviceReplaySamples(NamedTuple):
    """A batch drawn from :class:`DeviceReplayBuffer`; ``batch = n_envs * (batch_size // n_envs)``."""

    #: Raw (unnormalised) observations, ``(batch, *obs_shape)`` (a dict for Dict spaces)
    observations: TensorObs
    #: Actions scaled to [-1, 1], ``(batch, action_dim)``
    actions: th.Tensor
    #: Observation ``k`` steps later, the true final observation when the episode ended
    next_observations: TensorObs
    #: Discounted sum of the ``k`` rewards, ``(batch,)``
    rewards: th.Tensor
    #: Bootstrap factor ``gamma ** k * (1 - terminated)``, ``(batch,)``
    discounts: th.Tensor
    #: 1 for a transition, 0 for a draw that hit a final-observation slot (to be ignored), ``(batch,)``
    weights: th.Tensor


def observation_shapes(observation_space: spaces.Space) -> dict[str, tuple[int, ...]]:
    """:return: The shape of every stored observation key."""
    if isinstance(observation_space, spaces.Dict):
        return {key: tuple(space.shape) for key, space in observation_space.spaces.items()}  # type: ignore[misc]
    return {BOX_KEY: tuple(observation_space.shape)}  # type: ignore[arg-type]


def nbytes_per_slot(observation_space: spaces.Space, action_space: spaces.Space) -> int:
    """:return: Bytes one slot of one env takes (float32 observations and actions, reward, 3 flags)."""
    obs_numel = sum(int(np.prod(shape)) for shape in observation_shapes(observation_space).values())
    return 4 * (obs_numel + get_action_dim(action_space) + 1) + 3


def available_memory(device: th.device) -> int:
    """:return: Bytes that can still be allocated on ``device`` (free GPU memory, or available RAM)."""
    if device.type == "cuda":
        free, _ = th.cuda.mem_get_info(device)
        return int(free)
    if psutil is None:  # pragma: no cover
        return 2**63 - 1
    return int(psutil.virtual_memory().available)


def check_timeout_handling(handle_timeout_termination: bool) -> None:
    """:raises ValueError: Unless ``handle_timeout_termination`` is a bool (False: SB3's truncations as terminations)."""
    if not isinstance(handle_timeout_termination, (bool, np.bool_)):
        raise ValueError(
            f"handle_timeout_termination must be True (truncated episodes bootstrap from their true final observation) "
            f"or False (truncations count as terminations, as in SB3), got {handle_timeout_termination!r}"
        )


def check_n_step_capacity(slots_per_env: int, n_envs: int, n_steps: int) -> None:
    """
    :raises ValueError: If an env's ring cannot hold an n-step window, its final observation and the latest observation
    """
    if slots_per_env < n_steps + 2:
        raise ValueError(
            f"buffer_size={slots_per_env * n_envs} gives {slots_per_env} slots per env for {n_envs} envs, "
            f"but n_steps={n_steps} needs at least {n_steps + 2} per env (buffer_size >= {(n_steps + 2) * n_envs})"
        )


def check_batch_size(batch_size: int, n_envs: int) -> None:
    """
    :raises ValueError: If ``batch_size`` is smaller than ``n_envs`` (each gradient step draws ``batch_size // n_envs``
        samples from every env); warns if it is not a multiple of it
    """
    if batch_size < n_envs:
        raise ValueError(
            f"batch_size={batch_size} is smaller than n_envs={n_envs}: "
            "each gradient step draws batch_size // n_envs samples from every env"
        )
    if batch_size % n_envs != 0:
        warnings.warn(
            f"batch_size={batch_size} is not a multiple of n_envs={n_envs}: "
            f"each gradient step uses {batch_size // n_envs * n_envs} samples"
        )


def check_buffer_size(
    buffer_size: int,
    n_envs: int,
    n_steps: int,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: th.device,
) -> None:
    """
    Refuse, before anything is allocated, a buffer too small for ``n_steps`` or larger than the
    free memory of its device.

    :raises ValueError: If an env's ring is too small for ``n_steps`` (see :func:`check_n_step_capacity`)
    :raises MemoryError: With the requested and free bytes and the largest ``buffer_size`` that fits
    """
    slots_per_env = buffer_size // n_envs
    check_n_step_capacity(slots_per_env, n_envs, n_steps)
    slot_bytes = nbytes_per_slot(observation_space, action_space) * n_envs
    requested = slot_bytes * slots_per_env
    free = available_memory(device)
    if requested > free:
        largest = (free // slot_bytes) * n_envs
        raise MemoryError(
            f"The replay buffer needs {requested:,} bytes ({requested / 2**30:.2f} GiB) on {device} "
            f"but only {free:,} bytes ({free / 2**30:.2f} GiB) are free. "
            f"The largest buffer_size that fits is {largest:,} transitions "
            f"({largest // n_envs:,} per env for {n_envs} envs)."
        )


class DeviceReplayBuffer(ReplayBuffer):
    """
    Replay buffer of torch tensors on the training device, one ring of
    ``buffer_size // n_envs`` slots per env.

    Each observation is stored exactly once: a slot holds an observation and the transition
    taken from it (action, reward, termination and truncation flags); the next observation is
    the next slot of the same env. When an episode ends, its true final observation gets a slot
    of its own (a *final slot*, with no transition) and the first observation of the next
    episode the slot after it, so truncated transitions bootstrap from the real final state and
    no second next-observation tensor is needed.

    Sampling draws ``batch_size // n_envs`` slots uniformly from every env. A draw that lands on
    a final slot gets weight 0 (the loss ignores it), so the remaining draws are exactly uniform
    over the stored transitions. n-step returns are computed at sample time from consecutive
    slots: a return stops at the first termination or truncation and at the latest observation,
    and is discounted by ``gamma ** k`` for the ``k`` steps it used.

    :param buffer_size: Number of transitions summed over envs (SB3's meaning);
        each env gets ``buffer_size // n_envs`` slots
    :param observation_space: Observation space (flat Box, or Dict of flat Boxes)
    :param action_space: Action space (Box)
    :param device: Device where the data lives and batches are produced
    :param n_envs: Number of parallel environments
    :param n_steps: Number of steps of the n-step return (at least 1; see :meth:`set_n_step_return`)
    :param gamma: Discount factor of the n-step return
    :param optimize_memory_usage: Accepted for SB3's API, either value: the layout always stores
        each observation once
    :param handle_timeout_termination: True: a truncated transition bootstraps from its true final observation;
        False (SB3's meaning): truncations are stored as terminations, whose bootstrap discount is 0 (also in
        n-step returns, which stop there in either case)
    """

    observations: dict[str, th.Tensor]  # type: ignore[assignment]
    actions: th.Tensor  # type: ignore[assignment]
    rewards: th.Tensor  # type: ignore[assignment]
    dones: th.Tensor  # type: ignore[assignment]
    terminations: th.Tensor
    final_slots: th.Tensor

    _tensor_attributes = ("actions", "rewards", "dones", "terminations", "final_slots", "_head", "_filled", "_env_index")

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        n_steps: int = 1,
        gamma: float = 0.99,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
    ):
        # ReplayBuffer.__init__ would allocate numpy arrays: only the base bookkeeping is reused
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        check_timeout_handling(handle_timeout_termination)
        self.optimize_memory_usage = optimize_memory_usage
        self.handle_timeout_termination = bool(handle_timeout_termination)
        check_buffer_size(buffer_size, n_envs, n_steps, observation_space, action_space, self.device)
        # Slots per env, as SB3's ReplayBuffer.buffer_size
        self.buffer_size = buffer_size // n_envs
        self.n_steps = n_steps
        self.gamma = gamma
        self.obs_shapes = observation_shapes(observation_space)
        self._is_dict = isinstance(observation_space, spaces.Dict)

        slots = (n_envs, self.buffer_size)
        self.observations = {
            key: th.zeros((*slots, *shape), dtype=th.float32, device=self.device) for key, shape in self.obs_shapes.items()
        }
        self.actions = th.zeros((*slots, self.action_dim), dtype=th.float32, device=self.device)
        self.rewards = th.zeros(slots, dtype=th.float32, device=self.device)
        # The episode ended with this transition (terminated or truncated), and ended in a terminal state
        self.dones = th.zeros(slots, dtype=th.bool, device=self.device)
        self.terminations = th.zeros(slots, dtype=th.bool, device=self.device)
        # The slot holds the final observation of an episode and no transition
        self.final_slots = th.zeros(slots, dtype=th.bool, device=self.device)
        # Slot of the latest observation of each env, and how many slots of each ring hold data
        self._head = th.zeros(n_envs, dtype=th.long, device=self.device)
        self._filled = th.zeros(n_envs, dtype=th.long, device=self.device)
        self._env_index = th.arange(n_envs, device=self.device)

    # ------------------------------------------------------------------ writing

    def store(
        self,
        obs: TensorObs,
        next_obs: TensorObs,
        actions: th.Tensor,
        rewards: th.Tensor,
        terminations: th.Tensor,
        truncations: th.Tensor,
    ) -> None:
        """
        Store one vector step (tensors on the buffer's device, leading dimension ``n_envs``).

        :param obs: Observations the actions were taken from
        :param next_obs: True next observations: the final observation for envs whose episode ended
        :param actions: Actions scaled to [-1, 1]
        :param rewards: Rewards
        :param terminations: True where the episode ended in a terminal state (no bootstrap)
        :param truncations: True where the episode was cut short (time limit): bootstrap from ``next_obs``
            (unless ``handle_timeout_termination`` is False: then stored as a termination)
        """
        envs, size = self._env_index, self.buffer_size
        ended = terminations | truncations
        if not self.handle_timeout_termination:
            # SB3's handle_timeout_termination=False: a time limit ends the episode as a termination would
            terminations = ended
        # After a final slot, the new episode's first observation goes into the next slot
        start = (self._head + self.final_slots[envs, self._head].long()) % size
        after = (start + 1) % size
        new_slots = 1 + ((start != self._head) | (self._filled == 0)).long()

        obs, next_obs = self._as_dict(obs), self._as_dict(next_obs)
        for key, storage in self.observations.items():
            storage[envs, start] = obs[key].float()
            storage[envs, after] = next_obs[key].float()
        self.actions[envs, start] = actions.float()
        self.rewards[envs, start] = rewards.float()
        self.dones[envs, start] = ended
        self.terminations[envs, start] = terminations
        self.final_slots[envs, start] = False
        self.final_slots[envs, after] = ended

        self._head = after
        self._filled = (self._filled + new_slots).clamp(max=size)
        self.pos = (self.pos + 1) % size
        self.full = self.full or self.pos == 0

    def add(
        self,
        obs: np.ndarray | dict[str, np.ndarray],
        next_obs: np.ndarray | dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's ``ReplayBuffer.add``: ``next_obs`` holds the terminal observation of finished envs and
        ``infos[i]["TimeLimit.truncated"]`` tells truncation from termination."""
        done = np.asarray(done, dtype=bool)
        truncated = truncation_flags(done, infos)
        self.store(
            to_device(obs, self.device),
            to_device(next_obs, self.device),
            th.as_tensor(np.asarray(action).reshape(self.n_envs, self.action_dim), device=self.device),
            th.as_tensor(np.asarray(reward), device=self.device),
            th.as_tensor(done & ~truncated, device=self.device),
            th.as_tensor(done & truncated, device=self.device),
        )

    def interrupt_episodes(self) -> None:
        """
        End every env's current episode as truncated at its latest observation.

        Called when the envs are reset outside the normal episode flow (at the start of
        ``learn()``), so the next stored observation never becomes the successor of a
        transition of the interrupted episode.
        """
        envs = self._env_index
        open_episode = (self._filled > 0) & ~self.final_slots[envs, self._head]
        previous = (self._head - 1) % self.buffer_size
        self.dones[envs, previous] |= open_episode
        self.final_slots[envs, self._head] |= open_episode

    def set_n_step_return(self, n_steps: int, gamma: float) -> None:
        """
        Compute the returns of later samples over ``n_steps`` steps discounted by ``gamma`` (they
        are computed at sample time, so a model loaded with other settings can keep its buffer).

        :raises ValueError: If the rings are too small for ``n_steps``
        """
        check_n_step_capacity(self.buffer_size, self.n_envs, n_steps)
        self.n_steps, self.gamma = n_steps, gamma

    def reset(self) -> None:
        super().reset()
        self._head.zero_()
        self._filled.zero_()
        self.final_slots.zero_()

    # ------------------------------------------------------------------ sampling

    def size(self) -> int:
        """:return: Number of stored transitions, summed over envs (synchronises with the device)."""
        envs = self._env_index
        candidates = (self._filled - 1).clamp(min=0).sum()
        finals = self.final_slots.sum() - self.final_slots[envs, self._head].sum()
        return int(candidates - finals)

    def sample(self, batch_size: int, env: Any = None) -> DeviceReplaySamples:  # type: ignore[override]
        """
        Draw ``batch_size // n_envs`` slots from every env.

        :param batch_size: Total number of draws (rounded down to a multiple of ``n_envs``)
        :param env: Unused (kept for SB3's signature): observations are normalised by the policy
        :return: A batch of ``n_envs * (batch_size // n_envs)`` samples
        """
        if self.pos == 0 and not self.full:
            raise ValueError("Cannot sample from an empty replay buffer")
        per_env = batch_size // self.n_envs
        # Candidate slots: every written slot but the latest observation (it has no transition yet)
        count = (self._filled - 1).clamp(min=1)
        oldest = (self._head - count) % self.buffer_size
        uniform = th.rand((self.n_envs, per_env), device=self.device)
        # min(): rounding of uniform * count can reach count itself
        offsets = th.minimum((uniform * count.unsqueeze(1)).long(), (count - 1).unsqueeze(1))
        slots = (oldest.unsqueeze(1) + offsets) % self.buffer_size
        return self._get_samples(slots)

    def _get_samples(self, batch_inds: th.Tensor, env: Any = None) -> DeviceReplaySamples:  # type: ignore[override]
        """
        Build the samples starting at given slots.

        :param batch_inds: Slot indices, ``(n_envs, per_env)``: row ``i`` indexes env ``i``'s ring
        :return: Flattened samples, env-major
        """
        size, n_steps = self.buffer_size, self.n_steps
        slots = batch_inds
        # Flat index into the (n_envs * size) rows of every storage tensor
        row = (self._env_index * size).unsqueeze(1)  # [n_envs, 1]
        steps = th.arange(n_steps, device=self.device)  # [n_steps]
        window = (slots.unsqueeze(-1) + steps) % size  # [n_envs, per_env, n_steps]
        window_rows = row.unsqueeze(-1) + window

        ended = self._take(self.dones, window_rows)  # [n_envs, per_env, n_steps]
        # Slots between each draw and the latest observation of its env (>= 1 for real transitions)
        age = (self._head.unsqueeze(1) - slots) % size  # [n_envs, per_env]
        ended_before = ended.long().cumsum(-1) - ended.long()
        # A step is used if it precedes the latest observation and no earlier step ended the episode
        used = (steps < age.unsqueeze(-1)) & (ended_before == 0)  # [n_envs, per_env, n_steps]
        n_used = used.sum(-1)  # [n_envs, per_env], >= 1

        gamma_powers = self.gamma ** th.arange(n_steps + 1, device=self.device, dtype=th.float32)
        step_rewards = self._take(self.rewards, window_rows)  # [n_envs, per_env, n_steps]
        returns = (step_rewards * used * gamma_powers[:n_steps]).sum(-1)
        last_rows = row + (slots + n_used - 1) % size
        next_rows = row + (slots + n_used) % size
        terminated = self._take(self.terminations, last_rows)
        discounts = gamma_powers[n_used] * (~terminated)
        weights = (~self._take(self.final_slots, row + slots)).float()

        start_rows = (row + slots).flatten()
        next_rows = next_rows.flatten()
        obs = {key: self._take(storage, start_rows) for key, storage in self.observations.items()}
        next_obs = {key: self._take(storage, next_rows) for key, storage in self.observations.items()}
        return DeviceReplaySamples(
            observations=self._from_dict(obs),
            actions=self._take(self.actions, start_rows),
            next_observations=self._from_dict(next_obs),
            rewards=returns.flatten(),
            discounts=discounts.flatten(),
            weights=weights.flatten(),
        )

    @staticmethod
    def _take(storage: th.Tensor, rows: th.Tensor) -> th.Tensor:
        """Rows of a ``(n_envs, size, ...)`` tensor by flat ``env * size + slot`` index, keeping the index's shape."""
        flat = storage.flatten(0, 1).index_select(0, rows.flatten())
        return flat.view(*rows.shape, *storage.shape[2:])

    # ------------------------------------------------------------------ conversions

    def _as_dict(self, obs: TensorObs) -> dict[str, th.Tensor]:
        return obs if isinstance(obs, dict) else {BOX_KEY: obs}

    def _from_dict(self, obs: dict[str, th.Tensor]) -> TensorObs:
        return obs if self._is_dict else obs[BOX_KEY]

    def to(self, device: th.device | str) -> "DeviceReplayBuffer":
        """Move the stored data to another device (in place)."""
        self.device = th.device(device)
        self.observations = {key: value.to(self.device) for key, value in self.observations.items()}
        for name in self._tensor_attributes:
            setattr(self, name, getattr(self, name).to(self.device))
        return self

    def __getstate__(self) -> dict[str, Any]:
        # Pickle CPU tensors so a buffer saved on a GPU loads on a machine without one
        state = self.__dict__.copy()
        state["observations"] = {key: value.cpu() for key, value in self.observations.items()}
        for name in self._tensor_attributes:
            state[name] = state[name].cpu()
        state["device"] = th.device("cpu")
        return state
