"""FastTD3 behaves like an SB3 off-policy algorithm (in the style of SB3's own test suite)."""

import json
import pathlib
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_fasttd3
from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.common import buffers
from sb3_fasttd3.common.buffers import DeviceReplayBuffer

# (tests/test_regression.py and tests/test_sb3_parity.py import counter_env, SMALL, both_algorithms and pendulum from here)
from tests.envs import ImageEnv, TransitionRecorder, counter_env, pendulum, recorded
from tests.helpers import SMALL, RecordingLogger, assert_same_state, both_algorithms, changed, parameters, small_model

# ---------------------------------------------------------------------------------------- basics


def test_package_exports():
    version_file = pathlib.Path(sb3_fasttd3.__file__).with_name("version.txt")
    assert sb3_fasttd3.__version__ == version_file.read_text().strip()
    assert FastTD3.policy_aliases["MlpPolicy"].__name__ == "FastTD3Policy"


def test_paper_defaults():
    model = FastTD3("MlpPolicy", pendulum(n_envs=4))
    assert (model.batch_size, model.tau, model.gamma, model.gradient_steps, model.policy_delay) == (32768, 0.1, 0.99, 2, 2)
    assert (model.num_atoms, model.v_min, model.v_max, model.std_min, model.std_max) == (101, "auto", "auto", 0.001, 0.4)
    # None means per env, resolved once the number of envs is known
    assert model.buffer_size == 10240 * 4 and model.learning_starts == 10 * 4
    assert [layer.out_features for layer in model.actor.mu if isinstance(layer, th.nn.Linear)] == [512, 256, 128, 1]
    for q_network in model.critic.q_networks:
        assert [layer.out_features for layer in q_network if isinstance(layer, th.nn.Linear)] == [1024, 512, 256, 101]
    assert len(model.critic.q_networks) == 2
    assert isinstance(model.actor.optimizer, th.optim.AdamW)
    assert model.actor.optimizer.param_groups[0]["weight_decay"] == 0.1
    assert model.critic.optimizer.param_groups[0]["lr"] == 3e-4
    # The actor starts near the zero action: output layer N(0, 0.01), zero bias
    output = model.actor.mu[-2]
    assert th.all(output.bias == 0) and output.weight.std().item() < 0.02


@both_algorithms
def test_buffer_is_allocated_by_learn(tmp_path, algorithm):
    model = small_model(algorithm=algorithm)
    assert model.replay_buffer is None
    model.learn(40)
    assert isinstance(model.replay_buffer, DeviceReplayBuffer)
    assert model.replay_buffer.buffer_size == 10240 and model.replay_buffer.observations["observation"].device == model.device
    model.save(tmp_path / "model.zip")
    assert algorithm.load(tmp_path / "model.zip").replay_buffer is None


@both_algorithms
@pytest.mark.parametrize("n_envs, gradient_steps, learning_starts", [(1, 2, 30), (3, 1, 0), (4, 3, 12)])
def test_n_updates_is_gradient_steps_per_vector_step(n_envs, gradient_steps, learning_starts, algorithm):
    model = small_model(pendulum(n_envs), algorithm=algorithm, gradient_steps=gradient_steps, learning_starts=learning_starts)
    vector_steps = 25
    model.learn(vector_steps * n_envs)
    trained_steps = sum(1 for k in range(1, vector_steps + 1) if k * n_envs > learning_starts)
    assert model._n_updates == gradient_steps * trained_steps


@both_algorithms
def test_predict_single_and_batched(algorithm):
    model = small_model(algorithm=algorithm)
    single, _ = model.predict(np.zeros(3, dtype=np.float32), deterministic=True)
    assert single.shape == (1,)
    batch, _ = model.predict(np.random.randn(5, 3).astype(np.float32))
    assert batch.shape == (5, 1) and np.all(np.abs(batch) <= 2.0)
    mean_reward, _ = evaluate_policy(model, pendulum(1), n_eval_episodes=1)
    assert np.isfinite(mean_reward)


@both_algorithms
def test_same_seed_same_result(algorithm):
    params = []
    for _ in range(2):
        model = small_model(pendulum(seed=3), algorithm=algorithm, seed=3, learning_starts=20)
        model.learn(120)
        params.append(model.get_parameters())
    assert_same_state(params[0], params[1])


def test_truncated_transitions_keep_the_true_final_observation():
    model = small_model(counter_env(n_envs=2, max_steps=5), learning_starts=0)
    model.learn(2 * 12)
    buffer = model.replay_buffer
    obs = buffer.observations["observation"]
    ends = 0
    for env in range(2):
        for slot in range(13):
            if buffer.dones[env, slot]:
                ends += 1
                # A time-limit end: bootstrapped, from the final observation t=5 of the same episode
                assert not buffer.terminations[env, slot]
                assert buffer.final_slots[env, slot + 1]
                assert obs[env, slot + 1].tolist() == [5.0, obs[env, slot, 1].item()]
                assert obs[env, slot + 2, 0].item() == 0.0  # then the reset observation
    assert ends == 2 * 2  # episodes of 5 steps in 12 steps per env


def test_noise_scales_are_redrawn_only_for_finished_envs():
    model = small_model(pendulum(n_envs=6))
    before = model.exploration_std.clone()
    assert th.all((before >= model.std_min) & (before <= model.std_max))
    dones = th.tensor([True, False, False, True, False, True])
    model._on_episodes_end(dones)
    after = model.exploration_std
    assert th.equal(after[~dones], before[~dones])
    assert th.all(after[dones] != before[dones])
    assert th.all((after >= model.std_min) & (after <= model.std_max))


def test_twin_critics_are_independent():
    model = small_model()
    obs, actions = th.randn(8, 3), th.rand(8, 1)
    logits = model.critic(obs, actions)
    logits[0].sum().backward()
    first, second = (q_network[0].weight.grad for q_network in model.critic.q_networks)
    assert first.abs().sum() > 0 and (second is None or th.all(second == 0))


@both_algorithms
@pytest.mark.parametrize(
    "v_min, v_max, policy_kwargs, expected",
    [
        (-250.0, 1250.0, dict(critic_initial_value=0.0), 0.0),  # 0, wherever the support's midpoint is
        (-100.0, 500.0, dict(critic_initial_value=0.0), 0.0),
        (0.0, 100.0, dict(critic_initial_value=40.0), 40.0),
        (-250.0, 1250.0, {}, 500.0),  # the default, PyTorch's initialisation: near the midpoint
    ],
)
def test_critics_start_at_their_initial_value(algorithm, v_min, v_max, policy_kwargs, expected):
    obs, actions = 3.0 * th.randn(512, 3), 2.0 * th.rand(512, 1) - 1.0
    model = small_model(
        algorithm=algorithm, v_min=v_min, v_max=v_max, num_atoms=101, policy_kwargs=dict(net_arch=[64, 64], **policy_kwargs)
    )
    for critic in (model.critic, model.critic_target):
        # Every input, both twins, within 2% of the support's width (5% for PyTorch's random outputs)
        tolerance = (0.02 if "critic_initial_value" in policy_kwargs else 0.05) * (v_max - v_min)
        assert (critic.q_values(obs, actions) - expected).abs().max().item() < tolerance


# ---------------------------------------------------------------------------------------- saving


@both_algorithms
def test_save_load_round_trip_is_exact(tmp_path, algorithm):
    model = small_model(algorithm=algorithm, learning_starts=20, normalize_reward=True)
    model.learn(300)
    model.save(tmp_path / "model.zip")
    loaded = algorithm.load(tmp_path / "model.zip", env=pendulum())

    assert_same_state(model.get_parameters(), loaded.get_parameters())
    assert_same_state(model.policy.state_dict(), loaded.policy.state_dict())
    # The algorithm's own state: FastTD3's per-env noise scales, FastSAC's temperature and its optimiser
    if algorithm is FastTD3:
        assert th.equal(model.exploration_std, loaded.exploration_std)
    else:
        assert th.equal(model.log_ent_coef, loaded.log_ent_coef) and model.log_ent_coef.item() != 0.0
        assert_same_state(model.ent_coef_optimizer.state_dict(), loaded.ent_coef_optimizer.state_dict())
    assert th.equal(model.discounted_returns, loaded.discounted_returns)
    normalizers = model.policy.obs_normalizer.normalizers, loaded.policy.obs_normalizer.normalizers
    assert normalizers[0]["observation"].count > 0 and th.equal(
        normalizers[0]["observation"].count, normalizers[1]["observation"].count
    )
    for name in ("num_timesteps", "_n_updates", "_episode_num", "buffer_size", "learning_starts", "batch_size", "v_min"):
        assert getattr(model, name) == getattr(loaded, name), name
    obs = np.random.randn(10, 3).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    # Device tensors and compiled callables are not pickled into the zip's data
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = json.loads(archive.read("data"))
    unpickled = {"_last_obs_tensor", "_monitor", "exploration_std", "log_ent_coef", "actor", "critic"}
    assert not unpickled & data.keys()


@both_algorithms
def test_load_then_continue_training(tmp_path, algorithm):
    model = small_model(algorithm=algorithm, learning_starts=20)
    model.learn(100)
    model.save(tmp_path / "model.zip")
    loaded = algorithm.load(tmp_path / "model.zip", env=pendulum(), device="cpu")
    n_updates = loaded._n_updates
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == 160
    assert loaded._n_updates == n_updates + 2 * 30
    # A different number of envs gets fresh per-env state
    wider = algorithm.load(tmp_path / "model.zip", env=pendulum(n_envs=4))
    wider.learn(40, reset_num_timesteps=False)
    assert wider.discounted_returns.shape == (4,)
    if algorithm is FastTD3:
        assert wider.exploration_std.shape == (4, 1)


@both_algorithms
def test_replay_buffer_save_load(tmp_path, algorithm):
    model = small_model(algorithm=algorithm, learning_starts=20, n_steps=2)
    model.learn(100)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    other = small_model(algorithm=algorithm)
    other.load_replay_buffer(tmp_path / "buffer.pkl")
    for name in DeviceReplayBuffer._tensor_attributes:
        assert th.equal(getattr(model.replay_buffer, name), getattr(other.replay_buffer, name)), name
    assert th.equal(model.replay_buffer.observations["observation"], other.replay_buffer.observations["observation"])
    other.learn(40, reset_num_timesteps=False)
    assert other.replay_buffer.size() > model.replay_buffer.size()
    with pytest.raises(ValueError, match="saved for 2 envs"):
        small_model(pendulum(n_envs=3), algorithm=algorithm).load_replay_buffer(tmp_path / "buffer.pkl")


@both_algorithms
def test_checkpoints_of_other_versions_and_algorithms_are_refused(tmp_path, algorithm):
    model = small_model(algorithm=algorithm)
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        files = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(files["data"])
    data["_fasttd3_checkpoint_format"] = 99
    data["_fasttd3_version"] = "9.9.9"
    with zipfile.ZipFile(tmp_path / "future.zip", "w") as archive:
        for name, content in files.items():
            archive.writestr(name, json.dumps(data) if name == "data" else content)
    with pytest.raises(ValueError, match=r"saved by sb3-fasttd3 9\.9\.9 \(checkpoint format 99\)"):
        algorithm.load(tmp_path / "future.zip")

    TD3("MlpPolicy", "Pendulum-v1", buffer_size=100).save(tmp_path / "td3.zip")
    with pytest.raises(ValueError, match=f"not a {algorithm.__name__} checkpoint"):
        algorithm.load(tmp_path / "td3.zip")


@both_algorithms
def test_set_env(algorithm):
    model = small_model(algorithm=algorithm, learning_starts=10)
    model.learn(20)
    model.set_env(pendulum(seed=5))
    model.learn(20, reset_num_timesteps=False)
    assert model.num_timesteps == 40
    with pytest.raises(AssertionError):
        model.set_env(pendulum(n_envs=3))


# ---------------------------------------------------------------------------------------- callbacks and logging


@both_algorithms
def test_eval_and_checkpoint_callbacks(tmp_path, algorithm):
    model = small_model(algorithm=algorithm, learning_starts=20)
    eval_callback = EvalCallback(pendulum(1), eval_freq=25, n_eval_episodes=1, log_path=str(tmp_path / "eval"))
    checkpoint = CheckpointCallback(save_freq=25, save_path=str(tmp_path / "ckpt"), name_prefix="fasttd3")
    model.learn(100, callback=[eval_callback, checkpoint])
    assert (tmp_path / "eval" / "evaluations.npz").exists()
    saved = sorted((tmp_path / "ckpt").glob("fasttd3_*_steps.zip"))
    assert len(saved) == 2  # calls 25 and 50 of the callback: 50 and 100 transitions
    algorithm.load(saved[-1]).predict(np.zeros(3, dtype=np.float32))


@both_algorithms
def test_callback_returning_false_stops_training(algorithm):
    class StopAfter(BaseCallback):
        def _on_step(self) -> bool:
            return self.n_calls < 7

    model = small_model(algorithm=algorithm, learning_starts=0)
    model.learn(1000, callback=StopAfter())
    assert model.num_timesteps == 7 * 2


@both_algorithms
@pytest.mark.parametrize("progress_bar", [True, False])
def test_logger_keys_and_progress_bar(capsys, progress_bar, algorithm):
    logger = RecordingLogger()
    model = small_model(algorithm=algorithm, env=counter_env(n_envs=2, max_steps=5), learning_starts=0)
    model.set_logger(logger)
    capsys.readouterr()
    model.learn(60, log_interval=2, progress_bar=progress_bar)
    expected = {"train/critic_loss", "train/actor_loss", "train/q_mean", "train/n_updates", "rollout/ep_rew_mean", "time/fps"}
    if algorithm is FastSAC:  # SB3 SAC's keys
        expected |= {"train/ent_coef", "train/ent_coef_loss"}
    assert expected <= logger.logged_keys()
    assert all(np.isfinite(logger.values("train/critic_loss")))
    # SB3's (rich) progress bar, complete at the end, is printed only when asked for (the logger prints nothing)
    output = "".join(capsys.readouterr())
    bar = ("100%", "60/60", "\u2501")  # the bar is a line of "heavy horizontal" box characters
    assert all(part in output for part in bar) if progress_bar else not any(part in output for part in bar), output


@both_algorithms
def test_tensorboard_logging(tmp_path, algorithm):
    model = small_model(
        algorithm=algorithm, env=counter_env(n_envs=2, max_steps=5), learning_starts=0, tensorboard_log=str(tmp_path)
    )
    model.learn(40, log_interval=1, tb_log_name="fasttd3")
    assert list(tmp_path.glob("fasttd3_1/events.out.tfevents.*"))


@both_algorithms
def test_cosine_learning_rate_schedule(algorithm):
    model = small_model(algorithm=algorithm, learning_starts=0, policy_kwargs=dict(net_arch=[16], learning_rate_end=3e-5))
    model.learn(200)
    assert model.critic.optimizer.param_groups[0]["lr"] == pytest.approx(3e-5, rel=0.01)
    with pytest.raises(ValueError, match="needs a float learning_rate"):
        small_model(algorithm=algorithm, learning_rate=lambda _: 1e-3, policy_kwargs=dict(learning_rate_end=1e-5))


@both_algorithms
def test_actor_learning_rate(tmp_path, algorithm):
    # The actor's own rate, the critics' (and a temperature's) staying learning_rate, through save and load
    model = small_model(algorithm=algorithm, learning_starts=0, policy_kwargs=dict(net_arch=[16], actor_learning_rate=1e-4))
    model.learn(40)
    optimizers = dict(
        actor=model.actor.optimizer, critic=model.critic.optimizer, ent_coef=getattr(model, "ent_coef_optimizer", None)
    )
    rates = {name: [group["lr"] for group in optimizer.param_groups] for name, optimizer in optimizers.items() if optimizer}
    assert rates.pop("actor") == [1e-4] and all(rate == [3e-4] for rate in rates.values()), rates
    model.save(tmp_path / "model")
    loaded = type(model).load(tmp_path / "model", env=model.get_env())
    loaded.learn(40, reset_num_timesteps=False)
    assert [group["lr"] for group in loaded.actor.optimizer.param_groups] == [1e-4]
    # With a schedule it keeps its proportion to the critics' rate (a third here), down to the end
    scheduled = dict(net_arch=[16], actor_learning_rate=1e-4, learning_rate_end=3e-5)
    model = small_model(
        algorithm=algorithm, env=counter_env(n_envs=2, max_steps=5), learning_starts=0, policy_kwargs=scheduled
    )
    logger = RecordingLogger()
    model.set_logger(logger)
    model.learn(200, log_interval=1)
    actor_rate, critic_rate = model.actor.optimizer.param_groups[0]["lr"], model.critic.optimizer.param_groups[0]["lr"]
    assert critic_rate == pytest.approx(3e-5, rel=0.01) and actor_rate == pytest.approx(critic_rate / 3)
    logged = zip(logger.values("train/actor_learning_rate"), logger.values("train/learning_rate"), strict=True)
    assert all(actor == pytest.approx(critic / 3) for actor, critic in logged)
    assert len(logger.values("train/actor_learning_rate")) > 10


def twin_margin_changes(model, steps: int = 10) -> list[float]:
    """
    Makes the target of twin 0 put its mass on the support's lowest atom and that of twin 1 on its highest, trains
    ``steps`` gradient steps, and returns each twin's change of ``logit(highest atom) - logit(lowest atom)`` (mean
    over a batch): with clipped double Q both twins learn the pessimistic target (both fall), without it each twin
    learns its own (twin 1 rises).
    """
    data = model.replay_buffer.sample(model.batch_size)

    def margins() -> th.Tensor:
        with th.no_grad():
            logits = model.critic(model.policy.obs_normalizer(data.observations), data.actions)  # [twins, batch, atoms]
        return (logits[..., -1] - logits[..., 0]).mean(dim=1)

    before = margins()
    for _ in range(steps):
        with th.no_grad():
            for twin, atom in ((0, 0), (1, -1)):
                output = [m for m in model.critic_target.q_networks[twin].modules() if isinstance(m, th.nn.Linear)][-1]
                output.weight.zero_()
                output.bias.fill_(-20.0)
                output.bias[atom] = 20.0
        model.train(gradient_steps=1, batch_size=model.batch_size)
    return (margins() - before).tolist()


def reward_scale_reference(recorders, gamma: float, max_abs_return: float) -> float:
    """:return: 1 / the std of the discounted returns of every env and step (bounded so that the largest fits)."""
    returns = []
    for recorder in recorders:
        discounted = 0.0
        for transition in recorder.transitions:
            discounted = gamma * discounted + transition.reward
            returns.append(discounted)
            if transition.terminated or transition.truncated:
                discounted = 0.0
    returns = np.array(returns)
    return 1.0 / max(returns.std() + 1e-8, np.abs(returns).max() / max_abs_return)


@both_algorithms
@pytest.mark.parametrize(
    "kwargs",
    [
        dict(use_cdq=False),
        dict(n_steps=3),
        dict(normalize_reward=True),
        dict(normalize_obs=False),
        dict(train_freq=3, gradient_steps=-1),
    ],
    ids=lambda kwargs: ",".join(f"{key}={value}" for key, value in kwargs.items()),
)
def test_variants_train(kwargs, algorithm):
    # Every variant trains, and does what it names (each check below also holds, the other way, for the others)
    n_envs, learning_starts, total = 2, 20, 420
    logger = RecordingLogger()
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0, wrapper_class=TransitionRecorder)  # pendulum(), recorded
    model = small_model(env, algorithm, learning_starts=learning_starts, **kwargs)
    model.set_logger(logger)
    actor, critic = parameters(model.actor), parameters(model.critic)
    model.learn(total, log_interval=1)
    losses = logger.values("train/critic_loss") + logger.values("train/actor_loss")
    assert losses and np.all(np.isfinite(losses))
    assert changed(actor, model.actor) and changed(critic, model.critic)
    recorders = recorded(env)

    # train_freq / gradient_steps: gradient_steps after each rollout of train_freq vector steps past learning_starts,
    # -1 meaning as many as the rollout's transitions
    train_freq, gradient_steps = kwargs.get("train_freq", 1), kwargs.get("gradient_steps", 2)
    rollout = train_freq * n_envs
    trained_rollouts = sum(1 for end in range(rollout, total + 1, rollout) if end > learning_starts)
    assert model._n_updates == (gradient_steps if gradient_steps >= 0 else rollout) * trained_rollouts

    # n_steps: the sampled discounts are gamma^k, k <= n_steps (Pendulum never terminates), mostly gamma^n_steps
    n_steps = kwargs.get("n_steps", 1)
    discounts, counts = th.unique(model.replay_buffer.sample(4000).discounts, return_counts=True)
    powers = [model.gamma**k for k in range(1, n_steps + 1)]
    assert all(any(value == pytest.approx(power) for power in powers) for value in discounts.tolist())
    assert discounts[counts.argmax()].item() == pytest.approx(powers[-1])

    # normalize_reward: the rewards are scaled by 1 / the std of the discounted returns (logged as train/reward_scale)
    if kwargs.get("normalize_reward", False):
        expected = reward_scale_reference(recorders, model.gamma, min(abs(model.v_min), abs(model.v_max)))
        assert model.reward_scaler.scale().item() == pytest.approx(expected, rel=1e-4)
        assert logger.values("train/reward_scale") and all(0.0 < value < 1.0 for value in logger.values("train/reward_scale"))
    else:
        assert "train/reward_scale" not in logger.logged_keys()

    # normalize_obs: the networks see the observations standardised by the statistics of every observation acted on
    obs = np.concatenate([np.stack(recorder.observations) for recorder in recorders])
    normalized = model.policy.obs_normalizer(th.as_tensor(obs)).numpy()
    if kwargs.get("normalize_obs", True):
        assert list(model.policy.obs_normalizer.normalizers) == ["observation"]
        statistics = model.policy.obs_normalizer.normalizers["observation"]
        assert statistics.count.item() == total
        np.testing.assert_allclose(statistics.mean.numpy(), obs.mean(axis=0), atol=1e-5)
        np.testing.assert_allclose(statistics.var.numpy(), obs.var(axis=0), rtol=1e-3)
        np.testing.assert_allclose(normalized.mean(axis=0), 0.0, atol=1e-4)
        assert "train/obs_std_min" in logger.logged_keys()
    else:
        assert len(model.policy.obs_normalizer.normalizers) == 0 and np.array_equal(normalized, obs)
        assert "train/obs_std_min" not in logger.logged_keys()

    # use_cdq: with clipped double Q, both twins learn the target of the pessimistic twin; without, each its own
    low_twin, high_twin = twin_margin_changes(model)
    assert low_twin < 0.0
    assert high_twin > 0.0 if not kwargs.get("use_cdq", True) else high_twin < 0.0


# ---------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(v_min=10.0, v_max=10.0), "v_min must be smaller than v_max"),
        (dict(num_atoms=1), r"num_atoms must be an integer >= 2 \(got 1\)"),
        (dict(std_min=0.5, std_max=0.1), "std_min must not exceed std_max"),
        (dict(n_steps=0), r"n_steps must be an integer >= 1 \(got 0\)"),
    ],
)
def test_bad_hyperparameters_are_refused_before_the_env_is_made(kwargs, message):
    # The env id does not exist: the hyperparameter check must come first
    with pytest.raises(ValueError, match=message):
        FastTD3("MlpPolicy", "NoSuchEnv-v0", **kwargs)


def test_bad_spaces_and_sizes_are_refused(monkeypatch):
    with pytest.raises(ValueError, match=r"continuous \(Box\) action space"):
        FastTD3("MlpPolicy", "CartPole-v1")
    with pytest.raises(ValueError, match="Image observations are not supported yet"):
        FastTD3("MlpPolicy", ImageEnv())
    with pytest.raises(ValueError, match="batch_size=2 is smaller than n_envs=4"):
        FastTD3("MlpPolicy", pendulum(n_envs=4), batch_size=2)
    with pytest.raises(ValueError, match="n_steps=3 needs at least 5 per env"):
        FastTD3("MlpPolicy", pendulum(n_envs=2), buffer_size=8, n_steps=3)
    monkeypatch.setattr(buffers, "available_memory", lambda device: 1_000_000)
    with pytest.raises(MemoryError, match="largest buffer_size that fits is"):
        FastTD3("MlpPolicy", pendulum(n_envs=2), buffer_size=10**9)


@both_algorithms
@pytest.mark.parametrize("nan_in, what", [("obs", "observation"), ("reward", "reward")])
def test_non_finite_env_outputs_are_refused_before_storing(nan_in, what, algorithm):
    model = algorithm("MlpPolicy", counter_env(n_envs=3, max_steps=50, nan_at=6, nan_in=nan_in), learning_starts=2, **SMALL)
    before = [p.clone() for p in model.policy.parameters()]
    with pytest.raises(ValueError, match=f"non-finite {what} from step\\(\\) for env index 1"):
        model.learn(100)
    assert model.num_timesteps == 5 * 3
    assert th.isfinite(model.replay_buffer.observations["observation"]).all()
    assert th.isfinite(model.replay_buffer.rewards).all()
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters()))  # it did train before


@both_algorithms
def test_buffer_memory_is_checked_again_before_allocating(monkeypatch, algorithm):
    model = small_model(algorithm=algorithm)
    monkeypatch.setattr(buffers, "available_memory", lambda device: 1_000)
    with pytest.raises(MemoryError):
        model.learn(10)
    assert model.replay_buffer is None


@both_algorithms
def test_gym_env_id_and_single_env(algorithm):
    model = algorithm("MlpPolicy", "Pendulum-v1", **SMALL, learning_starts=10)
    model.learn(30)
    assert model.n_envs == 1 and model._n_updates == 2 * 20
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)
