"""One rank of tests/test_distributed.py's runs, started with torchrun's environment variables
(``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``):

    python tests/distributed_check.py train <algo> <folder> [<model to start from>]
    python tests/distributed_check.py gradient <algo> <folder>
    python tests/distributed_check.py resume <algo> <folder> uninterrupted|first|first-rank-0|resumed
    python tests/distributed_check.py kill <algo> <folder>

Each rank prints one ``RESULT {json}`` line. Only the model writes files (rank 0's): the checks
compare the ranks through collectives and print what they found.
"""

import hashlib
import json
import os
import signal
import sys
import warnings
from pathlib import Path

import torch as th
import torch.distributed as dist
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastSAC, FastTD3
from tests.helpers import DISTRIBUTED

th.set_num_threads(1)
ALGORITHMS = {"fasttd3": FastTD3, "fastsac": FastSAC}
N_ENVS, TRANSITIONS = 2, 240


def make_env():
    # Short episodes, of other lengths on each rank: the ranks' episodes end at different steps
    length = 50 - 20 * int(os.environ.get("RANK", "0"))
    return make_vec_env("Pendulum-v1", n_envs=N_ENVS, env_kwargs=dict(max_episode_steps=length))


def model_state(model) -> list[th.Tensor]:
    """Everything that must agree across ranks: networks, normalisers, reward scaler, optimiser states."""
    tensors = [*model.policy.state_dict().values(), *model.reward_scaler.state_dict().values()]
    optimizers = [model.actor.optimizer, model.critic.optimizer]
    if getattr(model, "ent_coef_optimizer", None) is not None:
        # FastSAC's learned temperature
        tensors.append(model.log_ent_coef)
        optimizers.append(model.ent_coef_optimizer)
    for optimizer in optimizers:
        for state in optimizer.state_dict()["state"].values():
            tensors += [value for value in state.values() if isinstance(value, th.Tensor)]
    return [tensor.detach().double().reshape(-1) for tensor in tensors]


def digest(tensors: list[th.Tensor]) -> str:
    hasher = hashlib.sha256()
    for tensor in tensors:
        hasher.update(tensor.numpy().tobytes())
    return hasher.hexdigest()[:16]


def same_on_every_rank(tensors: list[th.Tensor]) -> bool:
    flat = th.cat(tensors)
    gathered = [th.empty_like(flat) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, flat)
    return all(th.equal(other, gathered[0]) for other in gathered)


def report(**values) -> None:
    print("RESULT " + json.dumps(dict(rank=int(os.environ["RANK"]), **values)), flush=True)


def train(algorithm, folder: Path, start_from: str | None) -> None:
    env = make_env()
    if start_from is None:
        # (distributed=True: required here; a single process loads the checkpoint all the same)
        model = algorithm("MlpPolicy", env, tensorboard_log=str(folder / "tb"), verbose=1, distributed=True, **DISTRIBUTED)
    else:
        model = algorithm.load(start_from, env)
    assert model._ranks.world_size == int(os.environ["WORLD_SIZE"])
    identical_at_start = same_on_every_rank(model_state(model))
    # Every rank asks for checkpoints and a final save, as an unchanged single-process script does
    checkpoints = CheckpointCallback(save_freq=60, save_path=str(folder / "checkpoints"))
    model.learn(TRANSITIONS, callback=checkpoints, log_interval=1, reset_num_timesteps=start_from is None)
    model.save(folder / "model.zip")
    model.save_replay_buffer(folder / "buffer.pkl")
    state = model_state(model)
    obs_count = model.policy.obs_normalizer.normalizers["observation"].count.item()
    report(
        identical_at_start=identical_at_start,
        identical=same_on_every_rank(state),
        digest=digest(state),
        num_timesteps=model.num_timesteps,
        n_updates=model._n_updates,
        obs_normalizer_count=obs_count,
        episodes=model._episode_num,
        own_episodes=len(model.ep_info_buffer),
    )


def gradient(algorithm, folder: Path) -> None:
    """The ranks' averaged critic gradient against the gradient of the loss on their batches concatenated."""
    # fp32: the two sides agree to float32 rounding, where bf16 autocast (amp="auto" on a CPU with bf16 units) rounds
    # each rank's batch and the concatenated one apart by about 2^-8
    model = algorithm("MlpPolicy", make_env(), target_policy_noise=0.0, amp=False, **DISTRIBUTED)
    model.learn(80)
    data = model.replay_buffer.sample(model.batch_size)
    data = data._replace(weights=th.ones_like(data.weights))
    params = model._critic_trained_params
    model.critic.optimizer.zero_grad()
    model._critic_loss(data)[0].backward()
    own = [p.grad.clone() for p in params]
    model._ranks.average_gradients(params)
    averaged = [p.grad.clone() for p in params]

    def gathered(tensor: th.Tensor) -> th.Tensor:
        parts = [th.empty_like(tensor) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, tensor.contiguous())
        return th.cat(parts)

    concatenated = data._replace(**{name: gathered(getattr(data, name)) for name in data._fields})
    reference = th.autograd.grad(model._critic_loss(concatenated)[0], params)
    error = max((a - r).abs().max().item() / r.abs().max().clamp(min=1e-12).item() for a, r in zip(averaged, reference))
    own_error = max((o - r).abs().max().item() / r.abs().max().clamp(min=1e-12).item() for o, r in zip(own, reference))
    report(relative_error=error, own_relative_error=own_error, batch=int(concatenated.rewards.shape[0]))


class SaveEveryRankAndStop(BaseCallback):
    """At ``at`` transitions every rank saves the model and its replay buffer (as SB3's callbacks do), then all stop."""

    def __init__(self, at: int, folder: Path, rank_0_alone: bool = False):
        super().__init__()
        self.at, self.folder, self.rank_0_alone = at, folder, rank_0_alone

    def _on_step(self) -> bool:
        if self.model.num_timesteps < self.at:
            return True
        if not self.rank_0_alone or os.environ["RANK"] == "0":
            self.model.save(self.folder / "model.zip")
            self.model.save_replay_buffer(self.folder / "buffer.pkl")
        return False


def without_drawing(function):
    """:return: What ``function()`` returns, with torch's random state put back after it (so that it draws nothing)."""
    state = th.get_rng_state()
    try:
        return function()
    finally:
        th.set_rng_state(state)


#: The warnings of a resume: a rank without its own saved state, envs whose state could not be restored
RESUME_WARNINGS = ("state of its own", "could not be restored")


def resume(algorithm, folder: Path, phase: str) -> None:
    """
    ``uninterrupted``: 240 transitions; ``first``: the same run saved by every rank at 120, then stopped (a crash);
    ``first-rank-0``: saved by rank 0 alone; ``resumed``: every rank loads the model and the buffer (its own where it
    saved one) and trains on to 240. Each rank reports what it draws next, a batch, and the final state's digest.
    """
    if phase in ("uninterrupted", "first", "first-rank-0"):
        # (The fitted support, which every rank must fit alike from the ranks' rewards and reward scale)
        model = algorithm("MlpPolicy", make_env(), distributed=True, **{**DISTRIBUTED, "v_min": "auto", "v_max": "auto"})
        stop = None if phase == "uninterrupted" else SaveEveryRankAndStop(TRANSITIONS // 2, folder, phase == "first-rank-0")
        model.learn(TRANSITIONS, callback=stop)
        supports = [model.critic.support, model.critic_target.support, model.reward_range]
        report(num_timesteps=model.num_timesteps, digest=digest(model_state(model)), same_support=same_on_every_rank(supports))
        return
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = algorithm.load(folder / "model.zip", env=make_env(), force_reset=False)
    model.load_replay_buffer(folder / "buffer.pkl")
    draws = without_drawing(lambda: th.rand(4).tolist())
    batch = without_drawing(lambda: digest([model.replay_buffer.sample(8).rewards.double()]))
    model.learn(TRANSITIONS - model.num_timesteps, reset_num_timesteps=False)
    report(
        num_timesteps=model.num_timesteps,
        digest=digest(model_state(model)),
        draws=draws,
        batch=batch,
        # What load() said about the rank's state and its envs' (said once, where said at all)
        warnings=[str(w.message) for w in caught if any(m in str(w.message) for m in RESUME_WARNINGS)],
    )


class KillRankOne(BaseCallback):
    """Rank 1 kills itself (SIGKILL: no clean-up, like a crash or an OOM kill) after ``at`` transitions."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if os.environ["RANK"] == "1" and self.model.num_timesteps >= self.at:
            os.kill(os.getpid(), signal.SIGKILL)
        return True


def kill(algorithm, folder: Path) -> None:
    model = algorithm("MlpPolicy", make_env(), **DISTRIBUTED)
    model.learn(100_000, callback=KillRankOne(at=60))
    report(finished=True)


if __name__ == "__main__":
    scenario, algo, folder = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    algorithm = ALGORITHMS[algo]
    if scenario == "train":
        train(algorithm, folder, sys.argv[4] if len(sys.argv) > 4 else None)
    elif scenario == "gradient":
        gradient(algorithm, folder)
    elif scenario == "resume":
        resume(algorithm, folder, sys.argv[4])
    else:
        kill(algorithm, folder)
