"""RL Zoo integration: the literal zoo commands in subprocesses, the hook, the sampler and the shipped hyperparameters."""

import importlib
import os
import site
import subprocess
import sys
import tempfile
from pathlib import Path

import optuna
import pytest
import yaml
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.common.vec_env import has_tensor_step
from sb3_fasttd3.zoo import algorithm_classes, backend_task, hyperparams_file, make_backend_env, tuned_hyperparameters
from sb3_fasttd3.zoo.hyperparams_opt import CONVERTERS, SAMPLERS

REPOSITORY = Path(__file__).resolve().parent.parent
HOOK_INSTALLED = any(
    (Path(path) / "sb3_fasttd3_zoo_hook.pth").exists() for path in [*site.getsitepackages(), site.getusersitepackages()]
)
needs_hook = pytest.mark.skipif(
    not HOOK_INSTALLED,
    reason="the .pth hook is installed by a regular (non-editable) install, as .ci/run does; "
    "editable installs use `python -m sb3_fasttd3.zoo`",
)
# Small and fast: a few hundred transitions, no periodic evaluation
TINY = ["--env", "Pendulum-v1", "--eval-freq", "-1", "--seed", "0", "--num-threads", "1"]


def run(args: list[str], cwd: Path, disable_hook: bool = False) -> subprocess.CompletedProcess:
    # The package of this checkout (in CI, the installed one) with the installed .pth hook;
    # SDL_VIDEODRIVER: Pendulum renders with pygame, without a screen
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SDL_VIDEODRIVER": "dummy", "PYTHONPATH": str(REPOSITORY)}
    if disable_hook:
        env["SB3_FASTTD3_DISABLE_ZOO_HOOK"] = "1"
    # cwd is a temporary folder, as for a user
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def trained_model(log_folder: Path, algo: str = "fasttd3") -> Path:
    (model,) = log_folder.glob(f"{algo}/Pendulum-v1_*/Pendulum-v1.zip")
    return model


@pytest.mark.slow
@needs_hook
def test_literal_zoo_train_enjoy_record_video_and_continue(tmp_path):
    result = run(["-m", "rl_zoo3.train", "--algo", "fasttd3", *TINY, "-n", "320", "-f", "logs"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "sb3_fasttd3/hyperparams/fasttd3.yml" in result.stdout  # the shipped file, without -conf
    model_path = trained_model(tmp_path / "logs")
    assert FastTD3.load(model_path).num_timesteps == 320

    result = run(
        ["-m", "rl_zoo3.enjoy", "--algo", "fasttd3", "--env", "Pendulum-v1", "-f", "logs", "-n", "250", "--no-render"],
        tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Mean reward" in result.stdout

    video_args = ["-m", "rl_zoo3.record_video", "--algo", "fasttd3", "--env", "Pendulum-v1", "-f", "logs", "-n", "100"]
    result = run([*video_args, "-o", "videos"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert list((tmp_path / "videos").glob("*fasttd3-Pendulum-v1*.mp4"))

    # -i continues from the saved weights (the zoo restarts the timestep counter, as for SB3's algorithms)
    continue_args = ["-m", "rl_zoo3.train", "--algo", "fasttd3", *TINY, "-n", "320", "-f", "more", "-i", str(model_path)]
    result = run(continue_args, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    first, continued = FastTD3.load(model_path), FastTD3.load(trained_model(tmp_path / "more"))
    # 20 vector steps of 16 envs, the last 10 after learning_starts, 2 gradient steps each, in each run
    assert first._n_updates == 20 and continued._n_updates == 40


@pytest.mark.slow
@needs_hook
def test_literal_zoo_train_and_enjoy_with_fastsac(tmp_path):
    result = run(["-m", "rl_zoo3.train", "--algo", "fastsac", *TINY, "-n", "320", "-f", "logs"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "sb3_fasttd3/hyperparams/fastsac.yml" in result.stdout  # its own shipped file, without -conf
    assert FastSAC.load(trained_model(tmp_path / "logs", "fastsac")).num_timesteps == 320
    result = run(
        ["-m", "rl_zoo3.enjoy", "--algo", "fastsac", "--env", "Pendulum-v1", "-f", "logs", "-n", "250", "--no-render"],
        tmp_path,
    )
    assert result.returncode == 0 and "Mean reward" in result.stdout, result.stderr[-3000:]
    video_args = ["-m", "rl_zoo3.record_video", "--algo", "fastsac", "--env", "Pendulum-v1", "-f", "logs", "-n", "100"]
    result = run([*video_args, "-o", "videos"], tmp_path)
    assert result.returncode == 0 and list((tmp_path / "videos").glob("*fastsac-Pendulum-v1*.mp4")), result.stderr[-3000:]


@pytest.mark.slow
@needs_hook
@pytest.mark.parametrize("algo", ["fastsac"])  # (fasttd3: two workers on one storage, below)
def test_zoo_optimize_runs_two_trials(tmp_path, algo):
    args = ["-m", "rl_zoo3.train", "--algo", algo, *TINY, "-n", "200", "-f", "logs", "-optimize"]
    args += ["--n-trials", "2", "--n-jobs", "1", "--sampler", "random", "--pruner", "none"]
    args += ["--n-evaluations", "1", "--eval-episodes", "1", "--no-optim-plots"]
    result = run(args, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Number of finished trials:  2" in result.stdout


@pytest.mark.slow
def test_two_optimize_workers_share_one_sqlite_study(tmp_path):
    # The study (and the storage's tables) made once first, as the README says: two processes creating an SQLite
    # schema at the same instant collide ("table ... already exists"); then two -optimize workers started together
    # (other seeds: other sampled settings)
    optuna.create_study(storage=f"sqlite:///{tmp_path / 'study.db'}", study_name="pendulum", direction="maximize")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPOSITORY)}
    workers = []
    for seed in (1, 2):
        args = ["-m", "sb3_fasttd3.zoo", "train", "--algo", "fasttd3", "--env", "Pendulum-v1", "--eval-freq", "-1"]
        args += ["--seed", str(seed), "--num-threads", "1", "-n", "200", "-f", f"logs{seed}", "-optimize"]
        args += ["--n-trials", "2", "--sampler", "random", "--pruner", "none", "--n-evaluations", "1"]
        args += ["--eval-episodes", "1", "--no-optim-plots", "--storage", "sqlite:///study.db", "--study-name", "pendulum"]
        workers.append(subprocess.Popen([sys.executable, *args], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True))  # fmt: skip
    for worker in workers:
        _, stderr = worker.communicate(timeout=600)
        assert worker.returncode == 0, stderr[-3000:]
    trials = optuna.load_study(study_name="pendulum", storage=f"sqlite:///{tmp_path / 'study.db'}").trials
    assert sorted(trial.number for trial in trials) == [0, 1, 2, 3]
    assert all(trial.state == optuna.trial.TrialState.COMPLETE for trial in trials)
    assert len({trial.params["learning_rate"] for trial in trials}) == 4


@pytest.mark.slow
def test_zoo_under_torchrun_writes_one_run(tmp_path):
    # Two data-parallel ranks through the package's zoo route: one run folder, one model, no leftovers
    args = ["-m", "torch.distributed.run", "--nproc_per_node=2", "-m", "sb3_fasttd3.zoo", "train", "--algo", "fasttd3"]
    result = run([*args, *TINY, "-n", "320", "-f", "logs"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert [path.name for path in (tmp_path / "logs" / "fasttd3").iterdir()] == ["Pendulum-v1_1"]
    model = FastTD3.load(trained_model(tmp_path / "logs"))
    assert model.num_timesteps == 320  # per rank
    assert len(list((tmp_path / "logs" / "fasttd3" / "Pendulum-v1_1").glob("*.monitor.csv"))) == model.n_envs
    assert not list(Path(tempfile.gettempdir()).glob("sb3_fasttd3_rank1_*"))


@pytest.mark.slow
@needs_hook
def test_zoo_trains_and_enjoys_on_a_batched_backend(tmp_path):
    (tmp_path / "hopper.yml").write_text(
        "envpool/Hopper-v5:\n  n_timesteps: 480\n  policy: MlpPolicy\n  n_envs: 8\n  batch_size: 64\n"
        "  learning_starts: 80\n  policy_kwargs: 'dict(net_arch=[32, 32])'\n"
    )
    args = ["-m", "rl_zoo3.train", "--algo", "fasttd3", "--env", "envpool/Hopper-v5", "--eval-freq", "240"]
    result = run([*args, "--eval-episodes", "2", "--seed", "0", "-f", "logs", "-conf", "hopper.yml"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    (model_path,) = (tmp_path / "logs").glob("fasttd3/envpool-Hopper-v5_*/envpool-Hopper-v5.zip")
    model = FastTD3.load(model_path)
    assert model.num_timesteps == 480 and model.n_envs == 8
    result = run(
        ["-m", "rl_zoo3.enjoy", "--algo", "fasttd3", "--env", "envpool/Hopper-v5", "-f", "logs", "-n", "300"], tmp_path
    )
    assert result.returncode == 0 and "Mean reward" in result.stdout, result.stderr[-3000:]


def test_disabled_hook_gives_the_zoo_error_and_the_explicit_route_works(tmp_path):
    result = run(["-m", "rl_zoo3.train", "--algo", "fasttd3", *TINY, "-n", "100"], tmp_path, disable_hook=True)
    assert result.returncode == 2
    assert "invalid choice: 'fasttd3'" in result.stderr
    # The explicit route registers FastTD3 itself (this is also what editable installs use)
    result = run(["-m", "sb3_fasttd3.zoo", "train", "--algo", "fasttd3", *TINY, "-n", "160", "-f", "logs"], tmp_path, True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert FastTD3.load(trained_model(tmp_path / "logs")).num_timesteps == 160


def test_the_hook_does_not_import_torch_at_start():
    result = subprocess.run(
        [sys.executable, "-c", "import sys; print('torch' in sys.modules, 'sb3_fasttd3' in sys.modules)"],
        capture_output=True,
        text=True,
    )
    assert result.stdout.strip() == "False False"


@pytest.mark.parametrize("algo", ["fasttd3", "fastsac"])
@pytest.mark.parametrize("seed", range(8))
def test_sampled_hyperparameters_build_a_model(seed, algo):
    trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed)).ask()
    kwargs = SAMPLERS[algo](trial, n_actions=1, n_envs=4, additional_args={})
    # The support is not sampled: the default fits itself to the rewards seen
    assert "v_min" not in kwargs and "v_max" not in kwargs
    if algo == "fasttd3":
        assert kwargs["std_min"] <= kwargs["std_max"]
    model = algorithm_classes()[algo]("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=4), buffer_size=4000, **kwargs)
    assert model.batch_size >= 4 and model.v_min == model.v_max == "auto"


def test_trials_of_a_study_that_sampled_the_support_still_convert():
    stored = dict(learning_rate=3e-4, batch_size_pow=10, gradient_steps=2, n_steps=1, one_minus_gamma=0.01)
    stored.update(net_arch="small", v_bound_log10=2.0, support="negative", std_min=0.01, std_range=0.3)
    kwargs = CONVERTERS["fasttd3"](stored)
    assert (kwargs["v_min"], kwargs["v_max"]) == (-100.0, 10.0)


@pytest.mark.parametrize("algo, variant", [("fasttd3", "cpu"), ("fastsac", "cpu"), ("fasttd3", "simbav2")])
def test_every_cpu_entry_builds_a_model(algo, variant):
    with open(hyperparams_file(algo, variant)) as file:
        env_ids = list(yaml.safe_load(file))
    algorithm = algorithm_classes()[algo]
    for env_id in env_ids:
        entry = tuned_hyperparameters(env_id, variant, algo=algo)
        if env_id.startswith("playground/"):
            # (JAX compilation takes minutes: checked in test_playground.py) the arguments alone
            algorithm(entry.policy, None, **entry.kwargs, _init_setup_model=False)
            continue
        make = make_backend_env if backend_task(env_id) else (lambda env_id, n_envs, seed: make_vec_env(env_id, n_envs, seed))
        env = make(env_id, entry.n_envs, seed=0)
        model = algorithm(entry.policy, env, **entry.kwargs)
        assert model.n_envs == entry.n_envs, env_id
        env.close()


@pytest.mark.parametrize(
    "algo, variant, module",
    [
        ("fasttd3", "gpu", "gpu"),
        ("fasttd3", "gpu", "fasttd3_gpu"),
        ("fastsac", "gpu", "fastsac_gpu"),
        ("fasttd3", "simbav2_gpu", "fasttd3_simbav2_gpu"),
    ],
)
def test_gpu_entries_are_valid(algo, variant, module):
    hyperparams = importlib.import_module(f"sb3_fasttd3.hyperparams.{module}").hyperparams
    assert {
        "playground/T1JoystickFlatTerrain",
        "playground/G1JoystickFlatTerrain",
        "envpool/Humanoid-v5",
    } <= hyperparams.keys()
    for env_id in hyperparams:
        entry = tuned_hyperparameters(env_id, variant, algo=algo)
        # The paper's batch; the reference's SimbaV2 recipe: batch 8192, critic 512 x 2 blocks, actor 256 x 1
        simbav2 = variant == "simbav2_gpu"
        assert entry.kwargs["batch_size"] == (8192 if simbav2 else 32768) and entry.n_envs >= 128, env_id
        if simbav2:
            assert entry.policy.startswith("SimbaV2") and entry.kwargs["policy_kwargs"] == dict(
                net_arch=dict(pi=[256], qf=[512, 512]), learning_rate_end=3e-5, optimizer_kwargs=dict(weight_decay=0.0)
            )
        model = algorithm_classes()[algo](entry.policy, None, **entry.kwargs, _init_setup_model=False)
        assert model.learning_rate == 3e-4 or not simbav2
    with pytest.raises(KeyError, match=f"No {algo} hyperparameters for 'CartPole-v1'"):
        tuned_hyperparameters("CartPole-v1", algo=algo)


def test_unknown_hyperparameter_variant_names_the_shipped_files():
    with pytest.raises(ValueError, match=r"No 'simbav2' hyperparameters for 'fastsac'.*'simbav2_gpu'"):
        tuned_hyperparameters("Pendulum-v1", "simbav2", algo="fastsac")


def test_prefixed_env_ids_make_batched_envs():
    assert backend_task("envpool/Hopper-v5") == ("envpool", "Hopper-v5")
    assert backend_task("playground/CheetahRun") == ("playground", "CheetahRun")
    assert backend_task("Hopper-v5") is None and backend_task("ALE/Pong-v5") is None
    env = make_backend_env("envpool/Hopper-v5", 3, seed=2**32 - 5)  # the zoo draws uint32 seeds
    assert env.num_envs == 3 and has_tensor_step(env)
