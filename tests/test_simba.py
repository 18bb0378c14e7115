"""SimbaV2 networks and SimNorm: weights on the unit sphere, simplices, learning, saving, bf16 and compile."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.common.simba import HyperLinear, SimbaV2Network, SimNorm, hyper_weights, l2_normalize, make_network
from sb3_fasttd3.zoo import tuned_hyperparameters
from tests.envs import pendulum
from tests.helpers import PENDULUM, SMALL_SIMBA, assert_same_state, assert_solves_pendulum, both_algorithms, small_model


def row_norms(model) -> th.Tensor:
    weights = hyper_weights(model.actor) + hyper_weights(model.critic)
    return th.cat([weight.norm(dim=1) for weight in weights])


@both_algorithms
def test_simbav2_weights_stay_on_the_unit_sphere_after_updates(algorithm):
    model = small_model(pendulum(), algorithm, policy="SimbaV2Policy", config=SMALL_SIMBA)
    assert model.policy.network == "simbav2" and len(hyper_weights(model.critic)) == 2 * (1 + 2 * 2 + 2)
    before = [w.clone() for w in hyper_weights(model.actor)]
    model.learn(80)
    assert model._n_updates > 0 and any(not th.equal(a, b) for a, b in zip(before, hyper_weights(model.actor)))
    norms = row_norms(model)
    assert th.allclose(norms, th.ones_like(norms), atol=1e-5), (norms.min(), norms.max())


def test_simbav2_pieces_against_their_definitions():
    th.manual_seed(0)
    network = SimbaV2Network(5, 3, hidden_dim=16, num_blocks=2)
    x = th.randn(7, 5)
    # The embedding: the input and a constant 3.0, normalised, embedded, scaled, normalised
    embedded = network.embedding(x)
    shifted = l2_normalize(th.cat([x, th.full((7, 1), 3.0)], dim=1))
    expected = l2_normalize(network.embedding.scaler(shifted @ network.embedding.linear.weight.t()))
    assert th.allclose(embedded, expected, atol=1e-6)
    assert th.allclose(embedded.norm(dim=1), th.ones(7), atol=1e-5)
    # A block interpolates toward its normalised MLP output and stays on the sphere
    block = network.blocks[0]
    update = l2_normalize(block.contract(th.relu(block.scaler(block.expand(embedded))) + 1e-8))
    assert th.allclose(block(embedded), l2_normalize(embedded + block.alpha(update - embedded)), atol=1e-6)
    assert block.alpha.scale.shape == (16,)  # learnable per feature
    assert all(isinstance(layer, HyperLinear) and layer.bias is None for layer in (block.expand, block.contract))
    assert network(x).shape == (7, 3)


def test_simnorm_groups_sum_to_one():
    x = th.randn(4, 24) * 5
    y = SimNorm(8)(x)
    assert th.allclose(y.view(4, 3, 8).sum(-1), th.ones(4, 3), atol=1e-6) and (y >= 0).all()
    # In an MLP it replaces the last hidden activation; in SimbaV2, it normalises the head's hidden features
    mlp = make_network("mlp", 3, 2, [16, 8], th.nn.ReLU, simnorm_group_size=4, squash_output=True)
    assert isinstance(mlp[-3], SimNorm) and isinstance(mlp[-2], th.nn.Linear)
    outputs = []
    mlp[-3].register_forward_hook(lambda module, inputs, output: outputs.append(output))
    mlp(th.randn(5, 3))
    assert th.allclose(outputs[0].view(5, 2, 4).sum(-1), th.ones(5, 2), atol=1e-6)
    simba = make_network("simbav2", 3, 2, [16], th.nn.ReLU, simnorm_group_size=4)
    assert isinstance(simba[0].simnorm, SimNorm)
    with pytest.raises(ValueError, match="SimNorm's group size 5 must divide the width of the penultimate layer"):
        make_network("mlp", 3, 2, [16, 8], th.nn.ReLU, simnorm_group_size=5)
    with pytest.raises(ValueError, match="SimbaV2 needs net_arch as one width per block, all equal"):
        make_network("simbav2", 3, 2, [16, 8], th.nn.ReLU)


@both_algorithms
@pytest.mark.parametrize("policy, simnorm", [("SimbaV2Policy", None), ("SimbaV2Policy", 8), ("MlpPolicy", 8)])
def test_save_load_is_exact(tmp_path, algorithm, policy, simnorm):
    kwargs = {**SMALL_SIMBA, "policy_kwargs": {**SMALL_SIMBA["policy_kwargs"], "simnorm": simnorm}}
    if policy == "MlpPolicy":
        kwargs["policy_kwargs"]["net_arch"] = [32, 16]
    model = small_model(pendulum(), algorithm, policy=policy, config=kwargs)
    model.learn(60)
    model.save(tmp_path / "model.zip")
    loaded = algorithm.load(tmp_path / "model.zip")
    assert_same_state(model.policy.state_dict(), loaded.policy.state_dict())
    assert loaded.policy.network == model.policy.network and loaded.policy.simnorm == simnorm
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("amp", [False, True])
def test_simbav2_trains_under_bf16_autocast(amp):
    model = small_model(pendulum(), policy="SimbaV2Policy", config=SMALL_SIMBA, amp=amp)
    model.learn(60)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    norms = row_norms(model)
    assert th.allclose(norms, th.ones_like(norms), atol=1e-5)


@pytest.mark.slow
def test_simbav2_trains_compiled():
    model = small_model(pendulum(), policy="SimbaV2Policy", config=SMALL_SIMBA, compile=True)
    model.learn(60)
    assert model._critic_loss_fn.is_compiled and model._actor_loss_fn.is_compiled  # no fallback to eager
    norms = row_norms(model)
    assert th.allclose(norms, th.ones_like(norms), atol=1e-5)


@pytest.mark.slow
def test_simbav2_learns_pendulum():
    # The entry of hyperparams/fasttd3_simbav2.yml
    entry = tuned_hyperparameters("Pendulum-v1", "simbav2")
    env = make_vec_env("Pendulum-v1", n_envs=entry.n_envs, seed=0)
    assert_solves_pendulum(FastTD3(entry.policy, env, seed=0, **entry.kwargs), seed=0)


@pytest.mark.slow
def test_simnorm_learns_pendulum():
    kwargs = {**PENDULUM, "policy_kwargs": {**PENDULUM["policy_kwargs"], "simnorm": 8}}
    assert_solves_pendulum(FastSAC("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=16, seed=0), seed=0, **kwargs), seed=0)


@both_algorithms
def test_simbav2_networks_get_no_weight_decay_by_default_and_mlps_the_papers(algorithm):
    simba = algorithm("SimbaV2Policy", pendulum(), **SMALL_SIMBA)
    mlp = algorithm("MlpPolicy", pendulum(), batch_size=64)
    for model, decay in ((simba, 0.0), (mlp, 0.1)):
        assert {
            group["weight_decay"] for opt in (model.actor.optimizer, model.critic.optimizer) for group in opt.param_groups
        } == {decay}


def test_simnorm_in_an_mlp_follows_a_layer_norm_and_checkpoints_of_format_3_keep_their_layout():
    mlp = make_network("mlp", 3, 2, [16, 8], th.nn.ReLU, simnorm_group_size=4)
    assert [type(layer).__name__ for layer in mlp] == ["Linear", "ReLU", "Linear", "LayerNorm", "SimNorm", "Linear"]
    old = make_network("mlp", 3, 2, [16, 8], th.nn.ReLU, simnorm_group_size=4, simnorm_layer_norm=False)
    assert [type(layer).__name__ for layer in old] == ["Linear", "ReLU", "Linear", "SimNorm", "Linear"]
    # (tests/test_checkpoint_fixtures.py loads a format-3 FastSAC with SimNorm MLPs, saved by 3c52a3e)
