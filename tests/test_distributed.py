"""Data-parallel training on torch.distributed (gloo, CPU): two ranks started by the test, each a process
with torchrun's environment variables, running tests/distributed_check.py."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastSAC, FastTD3
from tests.distributed_check import TRANSITIONS, digest, make_env, model_state
from tests.helpers import DISTRIBUTED

CHECK = Path(__file__).resolve().parent / "distributed_check.py"
REPOSITORY = CHECK.parent.parent
ALGORITHMS = {"fasttd3": FastTD3, "fastsac": FastSAC}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def launch(scenario: str, algo: str, folder: Path, *args: str, timeout: float = 300, collective_timeout: int = 60):
    """:return: Each rank's (return code, stdout, stderr), with a run of ``distributed_check.py`` per rank."""
    port = free_port()
    processes = []
    for rank in range(2):
        env = {**os.environ, "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1",
               "MASTER_PORT": str(port), "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPOSITORY),
               "SB3_FASTTD3_DISTRIBUTED_TIMEOUT": str(collective_timeout)}  # fmt: skip
        command = [sys.executable, str(CHECK), scenario, algo, str(folder), *args]
        processes.append(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outputs = []
    for process in processes:
        try:
            stdout, stderr = process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for other in processes:
                other.kill()
            raise
        outputs.append((process.returncode, stdout, stderr))
    return outputs


def results(outputs) -> list[dict]:
    for returncode, _, stderr in outputs:
        assert returncode == 0, stderr[-3000:]
    found = [json.loads(line[len("RESULT ") :]) for _, stdout, _ in outputs for line in stdout.splitlines()
             if line.startswith("RESULT ")]  # fmt: skip
    return sorted(found, key=lambda result: result["rank"])


def files_under(folder: Path) -> list[str]:
    return sorted(str(path.relative_to(folder)) for path in folder.rglob("*") if path.is_file())


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["fasttd3", "fastsac"])
def test_ranks_stay_identical_only_rank_0_writes_and_checkpoints_move_between_runs(tmp_path, algo):
    algorithm = ALGORITHMS[algo]
    # A distributed run from scratch
    first = tmp_path / "first"
    outputs = launch("train", algo, first)
    rank_0, rank_1 = results(outputs)
    assert rank_0["identical_at_start"] and rank_0["identical"] and rank_1["identical"]
    assert rank_0["digest"] == rank_1["digest"]
    # Per-rank counts; the normaliser has seen both ranks' observations, every rank the episodes of both
    assert rank_0["num_timesteps"] == rank_1["num_timesteps"] == TRANSITIONS
    assert rank_0["obs_normalizer_count"] == 2 * TRANSITIONS
    assert rank_0["episodes"] == rank_1["episodes"] == rank_0["own_episodes"] + rank_1["own_episodes"]
    assert rank_1["own_episodes"] > rank_0["own_episodes"] > 0
    # Rank 0 alone printed and wrote the model, the buffer, the checkpoints and one TensorBoard run; rank 1 wrote
    # its own state and buffer beside them (for an exact resume of each rank)
    assert "Using cpu device" in outputs[0][1] and "total_timesteps_all_ranks | 400" in outputs[0][1]
    assert "RESULT" in outputs[1][1] and "Using" not in outputs[1][1] and "time/" not in outputs[1][1]
    written = files_under(first)
    checkpoints = [name for name in written if name.startswith("checkpoints/")]
    events = [name for name in written if name.startswith("tb/")]
    assert sorted(set(written) - set(checkpoints) - set(events)) == [
        "buffer.pkl",
        "buffer.rank1.pkl",
        "model.rank1.pt",
        "model.zip",
    ]
    zips, own_states = [n for n in checkpoints if n.endswith(".zip")], [n for n in checkpoints if n.endswith(".rank1.pt")]
    assert len(zips) == len(own_states) == len(checkpoints) // 2 == TRANSITIONS // (60 * 2)
    assert len(events) == 1 and events[0].startswith(f"tb/{algorithm.__name__}_1/")

    # The distributed checkpoint in a single process: the ranks' model, exactly
    loaded = algorithm.load(first / "model.zip", make_env())
    assert loaded._ranks.world_size == 1
    assert digest(model_state(loaded)) == rank_0["digest"]
    # ... which trains on its own and saves a single-process checkpoint
    loaded.learn(80, reset_num_timesteps=False)
    loaded.save(tmp_path / "single.zip")

    # A single-process checkpoint continued by two ranks
    second = tmp_path / "second"
    rank_0, rank_1 = results(launch("train", algo, second, str(tmp_path / "single.zip")))
    assert rank_0["identical_at_start"] and rank_0["identical"] and rank_1["digest"] == rank_0["digest"]
    assert rank_0["num_timesteps"] == TRANSITIONS + 80 + TRANSITIONS
    saved = ["buffer.pkl", "buffer.rank1.pkl", "model.rank1.pt", "model.zip"]
    assert files_under(second) == sorted([*saved, *[f"checkpoints/{name}" for name in os.listdir(second / "checkpoints")]])


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["fasttd3", "fastsac"])
def test_a_two_rank_save_and_load_continues_as_the_uninterrupted_run_with_each_rank_its_own_randomness(tmp_path, algo):
    uninterrupted = results(launch("resume", algo, tmp_path / "uninterrupted", "uninterrupted"))
    assert all(rank["same_support"] for rank in uninterrupted)  # the ranks fit one support from all their rewards
    first = results(launch("resume", algo, tmp_path / "run", "first"))
    assert [rank["num_timesteps"] for rank in first] == [TRANSITIONS // 2] * 2
    assert files_under(tmp_path / "run") == ["buffer.pkl", "buffer.rank1.pkl", "model.rank1.pt", "model.zip"]
    resumed = results(launch("resume", algo, tmp_path / "run", "resumed"))
    # Each rank draws its own noise and samples its own batches after the load ...
    assert resumed[0]["draws"] != resumed[1]["draws"] and resumed[0]["batch"] != resumed[1]["batch"]
    assert resumed[0]["warnings"] == resumed[1]["warnings"] == []
    # ... and the ranks continue bit for bit as the run that was never interrupted
    assert [rank["digest"] for rank in resumed] == [rank["digest"] for rank in uninterrupted]
    assert [rank["num_timesteps"] for rank in resumed] == [TRANSITIONS] * 2


@pytest.mark.slow
def test_a_save_by_rank_0_alone_does_not_hang_and_the_other_ranks_draw_their_own_streams_after_load(tmp_path):
    first = results(launch("resume", "fasttd3", tmp_path, "first-rank-0", timeout=120))
    assert [rank["num_timesteps"] for rank in first] == [TRANSITIONS // 2] * 2
    assert files_under(tmp_path) == ["buffer.pkl", "model.zip"]
    rank_0, rank_1 = results(launch("resume", "fasttd3", tmp_path, "resumed"))
    # Rank 1 starts from rank 0's model and transitions, with random streams of its own, and says so
    assert rank_0["draws"] != rank_1["draws"] and rank_0["batch"] != rank_1["batch"]
    assert (
        rank_0["warnings"] == []
        and len(rank_1["warnings"]) == 1
        and "Rank 1 found no state of its own" in rank_1["warnings"][0]
    )
    assert rank_0["digest"] == rank_1["digest"]  # the model stays one


@pytest.mark.slow
def test_averaged_gradient_is_the_gradient_of_the_concatenated_batch(tmp_path):
    rank_0, rank_1 = results(launch("gradient", "fasttd3", tmp_path))
    assert rank_0["batch"] == 2 * DISTRIBUTED["batch_size"]
    # Each rank's own gradient is not the concatenated batch's; the average is, to float32 rounding
    assert rank_0["own_relative_error"] > 1e-3 and rank_1["own_relative_error"] > 1e-3
    assert rank_0["relative_error"] < 1e-5 and rank_1["relative_error"] < 1e-5


@pytest.mark.slow
def test_a_killed_rank_makes_the_other_fail_clearly_instead_of_hanging(tmp_path):
    start = time.monotonic()
    (code_0, _, stderr_0), (code_1, _, _) = launch("kill", "fasttd3", tmp_path, timeout=240, collective_timeout=60)
    elapsed = time.monotonic() - start
    assert code_1 == -9  # SIGKILL
    assert code_0 != 0 and "DistributedError" in stderr_0, stderr_0[-3000:]
    assert "Another rank probably stopped" in stderr_0
    assert elapsed < 120


def test_a_single_process_ignores_distributed_auto_and_refuses_distributed_true():
    env = make_vec_env("Pendulum-v1", n_envs=2)
    assert FastTD3("MlpPolicy", env, **DISTRIBUTED)._ranks.world_size == 1
    with pytest.raises(ValueError, match="distributed=True needs several ranks: launch with torchrun"):
        FastTD3("MlpPolicy", env, distributed=True, **DISTRIBUTED)


def test_a_partial_torchrun_environment_is_refused_with_what_is_missing(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    monkeypatch.delenv("MASTER_PORT", raising=False)
    with pytest.raises(ValueError, match="MASTER_ADDR, MASTER_PORT are not set: launch with torchrun"):
        FastTD3("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2), **DISTRIBUTED)
    assert not th.distributed.is_initialized()


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="lists the process's threads from Linux's /proc")
def test_the_group_this_package_initialised_is_freed_with_its_threads_before_the_interpreter_shuts_down():
    # Left to the interpreter's shutdown, a gloo group's threads can abort the process (exit code -6). The model's
    # optimisers import torch._dynamo, which would hold the group in default arguments had it been imported after
    # the group's initialisation: the group would then outlive destroy_process_group
    script = (
        "import atexit, os, torch as th, torch.distributed as dist\n"
        "from sb3_fasttd3 import FastTD3\n"
        "from sb3_fasttd3.common.distributed import init_process_group_from_torchrun\n"
        "def gloo_threads():\n"
        "    names = (open(f'/proc/self/task/{task}/comm').read().strip() for task in os.listdir('/proc/self/task'))\n"
        "    return len([name for name in names if 'gloo' in name])\n"
        # Registered first, so it runs after this package's handler
        "atexit.register(lambda: print('at exit:', dist.is_initialized(), gloo_threads(), flush=True))\n"
        "init_process_group_from_torchrun(th.device('cpu'))\n"
        "FastTD3('MlpPolicy', 'Pendulum-v1', batch_size=8, policy_kwargs=dict(net_arch=[8]))\n"
        "print('initialised:', dist.is_initialized(), gloo_threads() > 0, flush=True)\n"
    )
    env = {**os.environ, "RANK": "0", "WORLD_SIZE": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()),
           "PYTHONPATH": str(REPOSITORY), "OMP_NUM_THREADS": "1"}  # fmt: skip
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.splitlines() == ["initialised: True True", "at exit: False 0"]
