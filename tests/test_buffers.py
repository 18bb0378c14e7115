"""The device replay buffer against a plain-Python reference of n-step transitions."""

import pickle

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_fasttd3.common import buffers
from sb3_fasttd3.common.buffers import DeviceReplayBuffer
from tests.envs import Transition
from tests.helpers import reference_n_step

OBS_SPACE = spaces.Box(-np.inf, np.inf, (2,), np.float32)  # [unique observation id, env index]
ACTION_SPACE = spaces.Box(-1, 1, (1,), np.float32)


class RandomEpisodes:
    """n_envs envs with random episode lengths, terminations, truncations and interruptions,
    feeding a DeviceReplayBuffer and recording the same transitions as plain lists."""

    def __init__(self, buffer: DeviceReplayBuffer, rng: np.random.Generator, end_probability: float):
        self.buffer, self.rng, self.end_probability = buffer, rng, end_probability
        self.n_envs = buffer.n_envs
        self.next_id = 0
        self.current = [self._new_id() for _ in range(self.n_envs)]
        self.history: list[list[Transition]] = [[] for _ in range(self.n_envs)]

    def _new_id(self) -> int:
        self.next_id += 1
        return self.next_id

    def _obs(self, ids) -> th.Tensor:
        return th.tensor([[obs_id, env] for env, obs_id in enumerate(ids)], dtype=th.float32)

    def step(self) -> None:
        rewards = self.rng.normal(size=self.n_envs).astype(np.float32)
        ended = self.rng.uniform(size=self.n_envs) < self.end_probability
        terminated = ended & (self.rng.uniform(size=self.n_envs) < 0.5)
        truncated = ended & ~terminated
        # The true next observation (the final one for finished episodes), then the env auto-resets
        next_ids = [self._new_id() for _ in range(self.n_envs)]
        self.buffer.store(
            self._obs(self.current),
            self._obs(next_ids),
            th.tensor(self.current, dtype=th.float32).unsqueeze(1),  # the action records the obs id too
            th.as_tensor(rewards),
            th.as_tensor(terminated),
            th.as_tensor(truncated),
        )
        for env in range(self.n_envs):
            self.history[env].append(
                Transition(self.current[env], float(rewards[env]), next_ids[env], bool(terminated[env]), bool(truncated[env]))
            )
            self.current[env] = self._new_id() if ended[env] else next_ids[env]

    def interrupt(self) -> None:
        """Reset every env outside the episode flow (as learn() does): open episodes end truncated."""
        self.buffer.interrupt_episodes()
        for env in range(self.n_envs):
            last = self.history[env][-1] if self.history[env] else None
            if last is not None and not (last.terminated or last.truncated):
                last.truncated = True
            self.current[env] = self._new_id()


def check_samples_against_reference(buffer: DeviceReplayBuffer, episodes: RandomEpisodes, draws_per_env: int) -> None:
    samples = buffer.sample(draws_per_env * buffer.n_envs)
    obs = samples.observations.numpy()
    next_obs = samples.next_observations.numpy()
    envs = obs[:, 1].astype(int)
    # Draws are env-major: batch_size // n_envs per env
    assert (envs == np.repeat(np.arange(buffer.n_envs), draws_per_env)).all()

    real = samples.weights.numpy() == 1.0
    by_obs_id = [{t.obs_id: i for i, t in enumerate(history)} for history in episodes.history]
    seen = [set() for _ in range(buffer.n_envs)]
    # Each stored transition is checked once (the observation id identifies it)
    _, first_draws = np.unique(obs[:, 0], return_index=True)
    for row in first_draws[real[first_draws]]:
        env, obs_id = envs[row], int(obs[row, 0])
        index = by_obs_id[env][obs_id]
        expected_return, expected_next_id, expected_discount = reference_n_step(
            episodes.history[env], index, buffer.n_steps, buffer.gamma
        )
        assert samples.actions[row, 0].item() == obs_id
        assert samples.rewards[row].item() == pytest.approx(expected_return, abs=1e-5)
        assert int(next_obs[row, 0]) == expected_next_id and next_obs[row, 1] == env
        assert samples.discounts[row].item() == pytest.approx(expected_discount, abs=1e-6)
        seen[env].add(index)

    for env, history in enumerate(episodes.history):
        # The buffer retains the newest transitions, a contiguous suffix of the history...
        retained = sorted(seen[env])
        assert retained == list(range(retained[0], len(history)))
        # ...filling the ring: a slot per transition, one per final observation of an episode, and one
        # for the latest observation unless that is the final observation of the last transition
        ends = sum(t.terminated or t.truncated for t in history[retained[0] :])
        last_ended = history[-1].terminated or history[-1].truncated
        slots_used = len(retained) + ends + (0 if last_ended else 1)
        assert slots_used <= buffer.buffer_size
        if retained[0] > 0:
            # The next-older transition was evicted only because it did not fit
            older = history[retained[0] - 1]
            assert slots_used + 1 + (older.terminated or older.truncated) > buffer.buffer_size


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_envs=st.integers(1, 3),
    n_steps=st.integers(1, 4),
    extra_slots=st.integers(0, 10),
    n_vector_steps=st.integers(1, 60),
    end_probability=st.sampled_from([0.0, 0.1, 0.3, 0.7]),
    interrupt_probability=st.sampled_from([0.0, 0.05]),
    gamma=st.sampled_from([0.9, 0.99]),
)
def test_n_step_samples_match_reference(
    seed, n_envs, n_steps, extra_slots, n_vector_steps, end_probability, interrupt_probability, gamma
):
    slots = n_steps + 2 + extra_slots
    buffer = DeviceReplayBuffer(slots * n_envs, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=n_envs, n_steps=n_steps, gamma=gamma)
    rng = np.random.default_rng(seed)
    th.manual_seed(seed)
    episodes = RandomEpisodes(buffer, rng, end_probability)
    for _ in range(n_vector_steps):
        if rng.uniform() < interrupt_probability:
            episodes.interrupt()
        episodes.step()
    # With at most 16 slots per env, 2000 draws miss a stored transition with probability < 1e-50
    check_samples_against_reference(buffer, episodes, draws_per_env=2000)


def test_draws_are_uniform_over_transitions():
    n_envs, slots = 2, 10
    buffer = DeviceReplayBuffer(n_envs * slots, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=n_envs)
    episodes = RandomEpisodes(buffer, np.random.default_rng(0), end_probability=0.3)
    for _ in range(50):
        episodes.step()
    th.manual_seed(0)
    samples = buffer.sample(200_000)
    real = samples.weights == 1
    obs = samples.observations[real]
    for env in range(n_envs):
        _, counts = th.unique(obs[obs[:, 1] == env, 0], return_counts=True)
        # Every stored transition of the env drawn equally often (within 5%)
        assert counts.float().std() / counts.float().mean() < 0.05


def test_size_counts_transitions():
    buffer = DeviceReplayBuffer(2 * 20, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2)
    episodes = RandomEpisodes(buffer, np.random.default_rng(1), end_probability=0.2)
    for n in range(1, 15):
        episodes.step()
        assert buffer.size() == 2 * n  # not full yet: every transition is kept
    with pytest.raises(ValueError, match="empty"):
        DeviceReplayBuffer(40, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2).sample(8)


def test_sb3_add_matches_store():
    """SB3's add(obs, next_obs, action, reward, done, infos) API fills the buffer as store() does."""
    rng = np.random.default_rng(3)
    by_add = DeviceReplayBuffer(24, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2, n_steps=2)
    by_store = DeviceReplayBuffer(24, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2, n_steps=2)
    for _ in range(30):
        obs, next_obs = rng.normal(size=(2, 2)), rng.normal(size=(2, 2))
        action, reward = rng.uniform(-1, 1, size=(2, 1)), rng.normal(size=2)
        done = rng.uniform(size=2) < 0.3
        truncated = done & (rng.uniform(size=2) < 0.5)
        infos = [{"TimeLimit.truncated": bool(t)} for t in truncated]
        by_add.add(obs, next_obs, action, reward, done, infos)
        by_store.store(
            th.as_tensor(obs),
            th.as_tensor(next_obs),
            th.as_tensor(action),
            th.as_tensor(reward),
            th.as_tensor(done & ~truncated),
            th.as_tensor(truncated),
        )
    for name in ("actions", "rewards", "dones", "terminations", "final_slots", "_head", "_filled"):
        assert th.equal(getattr(by_add, name), getattr(by_store, name)), name
    assert th.equal(by_add.observations["observation"], by_store.observations["observation"])


def test_dict_observations_store_each_key_once():
    space = spaces.Dict(
        {"state": spaces.Box(-1, 1, (3,), np.float32), "privileged_state": spaces.Box(-1, 1, (5,), np.float32)}
    )
    buffer = DeviceReplayBuffer(2 * 8, space, ACTION_SPACE, "cpu", n_envs=2)
    assert {key: tuple(v.shape) for key, v in buffer.observations.items()} == {
        "state": (2, 8, 3),
        "privileged_state": (2, 8, 5),
    }
    obs = {"state": th.rand(2, 3), "privileged_state": th.rand(2, 5)}
    next_obs = {"state": th.rand(2, 3), "privileged_state": th.rand(2, 5)}
    buffer.store(obs, next_obs, th.zeros(2, 1), th.ones(2), th.zeros(2, dtype=th.bool), th.zeros(2, dtype=th.bool))
    samples = buffer.sample(2)
    assert th.equal(samples.observations["state"], obs["state"])
    assert th.equal(samples.next_observations["privileged_state"], next_obs["privileged_state"])


def test_pickle_round_trip_is_exact():
    buffer = DeviceReplayBuffer(3 * 9, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=3, n_steps=3)
    episodes = RandomEpisodes(buffer, np.random.default_rng(4), end_probability=0.2)
    for _ in range(20):
        episodes.step()
    loaded = pickle.loads(pickle.dumps(buffer))
    for name in DeviceReplayBuffer._tensor_attributes:
        assert th.equal(getattr(loaded, name), getattr(buffer, name)), name
    assert th.equal(loaded.observations["observation"], buffer.observations["observation"])
    th.manual_seed(5)
    a = buffer.sample(30)
    th.manual_seed(5)
    b = loaded.sample(30)
    assert all(th.equal(x, y) for x, y in zip(a, b))


def test_too_small_and_too_large_buffers_are_refused(monkeypatch):
    with pytest.raises(ValueError, match="n_steps=3 needs at least 5"):
        DeviceReplayBuffer(2 * 4, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2, n_steps=3)
    monkeypatch.setattr(buffers, "available_memory", lambda device: 10_000)
    # 2 observation floats, 1 action, 1 reward and 3 flags: 19 bytes per slot per env
    with pytest.raises(MemoryError) as error:
        DeviceReplayBuffer(1000 * 4, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=4)
    message = str(error.value)
    assert "76,000 bytes" in message and "10,000 bytes" in message
    assert "largest buffer_size that fits is 524" in message  # 10_000 // (19 * 4) = 131 slots per env
