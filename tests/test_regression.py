"""Pinned training results: seeded short runs give bit-identical parameters across refactors (fp32, eager, CPU).

The digests were recorded from commit 279e5f4 (before the algorithm was separated from its plumbing),
with its fused Linear+ReLU kernels off in float32 (``FUSE_LINEAR_RELU = False`` there), which is the
float32 default since. A change of one of them means a change of behaviour: say so, and why, before
recording new figures.
"""

import hashlib

import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.envs import BatchedPendulumEnv
from tests.test_asymmetric import noisy_pendulum
from tests.test_fasttd3 import counter_env

FP32 = dict(batch_size=64, num_atoms=11, v_min=-100.0, v_max=100.0, amp=False, compile=False)
SMALL_NETS = dict(net_arch=[32, 32])


def trained(name: str) -> FastTD3:
    if name == "pendulum-nstep-reward-scaling":
        env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
        model = FastTD3("MlpPolicy", env, seed=0, n_steps=3, normalize_reward=True, learning_starts=20, **FP32,
                        policy_kwargs=SMALL_NETS)  # fmt: skip
        return model.learn(300)
    if name == "asymmetric-dict":
        env = noisy_pendulum(n_envs=2, seed=0)
        return FastTD3("MultiInputPolicy", env, seed=1, learning_starts=32, **FP32, policy_kwargs=SMALL_NETS).learn(200)
    if name == "tensor-env-no-cdq":
        env = BatchedPendulumEnv(8, seed=0)
        model = FastTD3("MlpPolicy", env, seed=2, use_cdq=False, policy_delay=1, learning_starts=64, **FP32,
                        policy_kwargs=SMALL_NETS)  # fmt: skip
        return model.learn(400)
    assert name == "terminations-nstep"
    env = counter_env(n_envs=2, max_steps=5, terminate_at=3)
    return FastTD3("MlpPolicy", env, seed=3, n_steps=2, learning_starts=8, **FP32, policy_kwargs=SMALL_NETS).learn(120)


@pytest.mark.parametrize(
    "name, digest",
    [
        ("pendulum-nstep-reward-scaling", "6ced30c0d82c7be7"),
        ("asymmetric-dict", "b86d9fbd4239463e"),
        ("tensor-env-no-cdq", "530c1386fa266e44"),
        ("terminations-nstep", "17e789bf2dd521a2"),
    ],
)
def test_seeded_training_gives_the_pinned_parameters(name, digest):
    model = trained(name)
    tensors = [*model.actor.parameters(), *model.critic.parameters(), *model.critic_target.parameters()]
    data = b"".join(tensor.detach().cpu().contiguous().numpy().tobytes() for tensor in tensors)
    assert hashlib.sha256(data).hexdigest()[:16] == digest
    assert all(th.isfinite(tensor).all() for tensor in tensors)
