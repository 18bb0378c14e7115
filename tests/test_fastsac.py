"""FastSAC's own pieces: the entropy-regularised C51 target, the squashed Gaussian, the temperature, its arguments."""

import math

import numpy as np
import pytest
import torch as th

from sb3_fasttd3 import FastSAC
from sb3_fasttd3.common.buffers import DeviceReplaySamples
from sb3_fasttd3.fastsac.policies import squashed_gaussian_log_prob
from tests.envs import counter_env, pendulum
from tests.helpers import SMALL, RecordingLogger, small_model


def test_the_entropy_regularised_target_on_a_hand_worked_case():
    # Support z = (-1, 0, 1), alpha = 0.5, log pi(a'|s') = -0.4, reward 0.3, discount gamma^k = 0.5:
    # target atoms R + gamma^k (z - alpha log pi) = 0.4 + 0.5 z = (-0.1, 0.4, 0.9); with next
    # probabilities (0.2, 0.5, 0.3) the projection puts (0.02, 0.51, 0.47) on the support (worked by hand:
    # -0.1 splits 0.1 / 0.9 between -1 and 0, 0.4 splits 0.6 / 0.4 between 0 and 1, 0.9 splits 0.1 / 0.9).
    model = FastSAC("MlpPolicy", pendulum(), num_atoms=3, v_min=-1.0, v_max=1.0, batch_size=64, amp=False, normalize_obs=False)
    model.log_ent_coef.data.fill_(math.log(0.5))
    batch = 4
    model.actor.action_log_prob = lambda obs: (th.zeros(batch, 1), th.full((batch,), -0.4))
    next_logits = th.tensor([0.2, 0.5, 0.3]).log().expand(2, batch, 3)
    critic_logits = th.tensor([0.1, 0.6, 0.3]).log().expand(2, batch, 3)
    model.critic_target.forward = lambda obs, actions: next_logits
    model.critic.forward = lambda obs, actions: critic_logits
    data = DeviceReplaySamples(
        observations=th.zeros(batch, 3),
        actions=th.zeros(batch, 1),
        next_observations=th.zeros(batch, 3),
        rewards=th.full((batch,), 0.3),
        discounts=th.full((batch,), 0.5),
        weights=th.ones(batch),
    )
    loss, stats = model._critic_loss(data)
    target = th.tensor([0.02, 0.51, 0.47])
    expected = -2 * (target * th.tensor([0.1, 0.6, 0.3]).log()).sum()  # cross-entropy summed over the twins
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert stats["q_mean"].item() == pytest.approx(-0.1 + 0.3, rel=1e-5)  # the critics' expectation
    assert stats["target_mass_below_support"] == 0 and stats["target_mass_above_support"] == 0
    # A termination (discount 0) keeps only the reward, no entropy bonus: every atom moves to 0.3,
    # which splits 0.7 / 0.3 between the atoms 0 and 1
    loss, _ = model._critic_loss(data._replace(discounts=th.zeros(batch)))
    expected = -2 * (th.tensor([0.0, 0.7, 0.3]) * th.tensor([0.1, 0.6, 0.3]).log()).sum()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


@pytest.mark.parametrize("seed", range(3))
def test_squashed_gaussian_log_prob_matches_torch_distributions(seed):
    generator = th.Generator().manual_seed(seed)
    mean = th.randn(64, 3, generator=generator) * 2
    log_std = th.rand(64, 3, generator=generator) * 4 - 3
    noise = th.randn(64, 3, generator=generator)
    pre_tanh = mean + log_std.exp() * noise
    reference = th.distributions.TransformedDistribution(
        th.distributions.Normal(mean.double(), log_std.exp().double()), [th.distributions.TanhTransform()]
    )
    expected = reference.log_prob(pre_tanh.double().tanh()).sum(-1)
    valid = pre_tanh.abs().max(-1).values < 4  # tanh in float64 stays invertible there
    log_prob = squashed_gaussian_log_prob(pre_tanh, noise, log_std)
    assert th.allclose(log_prob.double()[valid], expected[valid], atol=1e-4)


def test_the_temperature_is_learned_toward_the_target_entropy():
    logger = RecordingLogger()
    model = small_model(counter_env(n_envs=2, max_steps=5), FastSAC, learning_starts=20)
    assert model.target_entropy == -1.0  # "auto": -dim(A)
    assert model.log_ent_coef.exp().item() == pytest.approx(0.001)  # "auto_0.001", the FastSAC authors' start
    model.set_logger(logger)
    model.learn(300, log_interval=1)
    assert model.log_ent_coef.exp().item() != pytest.approx(0.001)
    values = logger.values("train/ent_coef")
    assert values and all(np.isfinite(values))
    # A fixed temperature has no optimiser and does not move
    fixed = small_model(pendulum(), FastSAC, learning_starts=20, ent_coef=0.05)
    fixed.learn(100)
    assert fixed.ent_coef_optimizer is None and fixed._current_ent_coef().item() == pytest.approx(0.05)
    assert FastSAC("MlpPolicy", pendulum(), ent_coef="auto", **SMALL).log_ent_coef.exp().item() == pytest.approx(1.0)


@pytest.mark.parametrize("target_entropy, direction", [(5.0, 1.0), (-20.0, -1.0)], ids=["above", "below"])
def test_the_temperature_rises_toward_a_target_above_the_entropy_and_falls_toward_one_below(
    monkeypatch, target_entropy, direction
):
    # SB3's temperature step: Adam on -log(alpha) * (log pi(a|s) + target_entropy), whose gradient is
    # -(mean log pi + target_entropy). A squashed action in [-1, 1] has an entropy of at most log 2, and here of
    # more than -20 (log std >= -5, and the counter env's best action is 0, far from the squashing's ends)
    model = small_model(counter_env(n_envs=2, max_steps=5), FastSAC, learning_starts=20, target_entropy=target_entropy)
    steps = []  # log(alpha) before each step of the temperature's optimiser, its gradient, log(alpha) after it
    real_step = model.ent_coef_optimizer.step

    def recorded_step(*args, **kwargs):
        before, gradient = model.log_ent_coef.item(), model.log_ent_coef.grad.item()
        result = real_step(*args, **kwargs)
        steps.append((before, gradient, model.log_ent_coef.item()))
        return result

    monkeypatch.setattr(model.ent_coef_optimizer, "step", recorded_step)
    logger = RecordingLogger()
    model.set_logger(logger)
    model.learn(300, log_interval=1)
    assert len(steps) == model._n_updates // model.policy_delay > 100
    before, gradients, after = (np.array(column) for column in zip(*steps))
    # Above the policy's entropy, the gradient is below -(target_entropy - log 2); below it, above -(target_entropy + 20)
    assert np.all(-direction * gradients > 0.0)
    if direction > 0:
        assert np.all(gradients < -(target_entropy - math.log(2.0)) + 0.5)
    # Every step moves log(alpha) the same way; the first by Adam's first step, the learning rate
    assert np.all(direction * (after - before) > 0.0) and np.array_equal(after[:-1], before[1:])
    assert after[0] - before[0] == pytest.approx(direction * model.learning_rate, rel=1e-3)
    # ...and Adam's steps from these gradients give the whole trajectory
    log_alpha = th.tensor(math.log(0.001), requires_grad=True)
    reference = th.optim.Adam([log_alpha], lr=model.learning_rate)
    for gradient in gradients:
        log_alpha.grad = th.tensor(gradient, dtype=th.float32)
        reference.step()
    assert log_alpha.item() == pytest.approx(after[-1], abs=1e-6)
    logged = logger.values("train/ent_coef")
    assert len(logged) > 10 and np.all(direction * np.diff(logged) > 0.0)


def test_deterministic_predict_is_the_mean_and_exploration_samples():
    model = small_model(pendulum(), FastSAC, learning_starts=0)
    model.learn(40)
    obs = np.random.default_rng(0).normal(size=(32, 3)).astype(np.float32)
    with th.no_grad():
        mean, _ = model.actor.distribution(model.policy.obs_normalizer(th.as_tensor(obs)))
    deterministic, _ = model.predict(obs, deterministic=True)
    assert np.allclose(deterministic, 2.0 * mean.tanh().numpy(), atol=1e-6)  # Pendulum's actions are in [-2, 2]
    assert np.array_equal(deterministic, model.predict(obs, deterministic=True)[0])
    assert not np.allclose(model.predict(obs)[0], deterministic)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(ent_coef="autox"), "ent_coef must be a float, 'auto' or 'auto_<initial value > 0>'"),
        (dict(ent_coef="auto_-1"), "ent_coef must be a float"),
        (dict(ent_coef=-0.1), r"ent_coef must be a number >= 0 \(got -0.1\)"),
        (dict(target_entropy="high"), "target_entropy must be a number"),
        (dict(use_sde=True), "use_sde=True is not supported"),
        (dict(policy_delay=0), r"policy_delay must be an integer >= 1"),
        (dict(target_update_interval=0), r"target_update_interval must be an integer >= 1"),
    ],
)
def test_bad_arguments_are_refused_before_the_env_is_made(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FastSAC("MlpPolicy", "NoSuchEnv-v0", **kwargs)


def test_target_update_interval():
    model = small_model(pendulum(), FastSAC, learning_starts=0, gradient_steps=1, target_update_interval=4)
    before = [p.clone() for p in model.critic_target.parameters()]
    model.learn(6)  # three gradient steps: no target update yet
    assert model._n_updates == 3 and all(th.equal(a, b) for a, b in zip(before, model.critic_target.parameters()))
    model.learn(2, reset_num_timesteps=False)
    assert not all(th.equal(a, b) for a, b in zip(before, model.critic_target.parameters()))


def test_max_grad_norm_clips_the_networks_but_not_the_temperature():
    # Adam moves log(alpha) by about the learning rate per step whatever the gradient's size, unless the gradient
    # is clipped below Adam's epsilon (1e-8): as neither reference clips it, a tiny max_grad_norm leaves it alone
    model = small_model(algorithm=FastSAC, max_grad_norm=1e-12, learning_starts=20, learning_rate=1e-3)
    before = model.log_ent_coef.item()
    model.learn(100)
    temperature_steps = model._n_updates // model.policy_delay
    assert temperature_steps >= 20
    assert abs(model.log_ent_coef.item() - before) > 0.5 * temperature_steps * 1e-3
