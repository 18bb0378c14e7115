"""Shared helpers of the benchmarks: machine description and hyperparameters from zoo-format files."""

import csv
import importlib.metadata
import json
import os
import platform
import subprocess
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
import yaml
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise

import sb3_fasttd3
from sb3_fasttd3.zoo import ALGORITHMS, backend_task, make_backend_env
from sb3_fasttd3.zoo import hyperparams_file as shipped_hyperparams_file


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            cpu = next(line.split(":", 1)[1].strip() for line in cpuinfo if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            flags = next((line.split(":", 1)[1].split() for line in cpuinfo if line.startswith("flags")), [])
    except OSError:
        flags = []
    return {
        "cpu": cpu,
        # Whether the processor multiplies bf16 matrices in hardware (AMX or AVX512-BF16): amp="auto" trains in bf16
        "bf16_units": "amx_bf16" in flags or "avx512_bf16" in flags,
        "cpu_capability": th.backends.cpu.get_cpu_capability(),
        "cores": os.cpu_count(),
        "torch": th.__version__,
        "torch_threads": th.get_num_threads(),
        "cuda": th.cuda.get_device_name() if th.cuda.is_available() else None,
        "python": platform.python_version(),
        "sb3_fasttd3": sb3_fasttd3.__version__,
        # The simulator's: MuJoCo 3.17 and 4.2 step Ant apart in the 8th digit, which a few hundred steps make a
        # different trajectory (HalfCheetah's too)
        **{package: installed_version(package) for package in ("mujoco", "gymnasium")},
    }


def installed_version(package: str) -> str | None:
    """:return: The installed version of ``package``, or None where it is not installed."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


#: The processors of the runs recorded before the metadata said whether a processor has bf16 units
#: (benchmarks/README.md, "Machines")
KNOWN_PROCESSORS = {
    "Intel(R) Xeon(R) Processor": "Intel Xeon, AMX (bf16 units)",
    "Intel(R) Xeon(R) Processor @ 2.00GHz": "Intel Xeon, AVX-512 (no bf16 units)",
    "AMD EPYC": "AMD EPYC, AVX2 (no bf16 units)",
}


def processor(metadata_path: Path) -> str:
    """:return: The processor a run's metadata (``learning.py``'s JSON) names: its model, its vector instructions
    where recorded (one model name has covered an AVX2 and an AVX512-BF16 processor) and whether it has bf16 units."""
    if not metadata_path.exists():
        return "unknown"
    machine = json.loads(metadata_path.read_text()).get("machine", {})
    cpu = machine.get("cpu", "unknown")
    if "bf16_units" not in machine:
        return KNOWN_PROCESSORS.get(cpu, cpu)
    capability = f", {machine['cpu_capability']}" if machine.get("cpu_capability") else ""
    return f"{cpu}{capability} ({'bf16 units' if machine['bf16_units'] else 'no bf16 units'})"


def code_version(repo: Path = Path(__file__).parent.parent) -> str | None:
    """The commit the figures were measured at (short hash), with ``+changes`` where the package or the benchmarks'
    code differed from it.

    :param repo: the checkout (this one by default)
    :return: the version, or None outside a git checkout
    """

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=False)

    try:
        head = git("rev-parse", "--short", "HEAD")
        if head.returncode != 0:
            return None
        # The results written while a lane runs are not code: they do not mark the commit as changed
        changed = git("diff", "--quiet", "HEAD", "--", "sb3_fasttd3", "benchmarks", ":(exclude)benchmarks/results")
    except OSError:
        return None
    return head.stdout.strip() + ("+changes" if changed.returncode != 0 else "")


def write_csv(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    """Write ``rows`` with a header, replacing the file (benchmarks rewrite theirs after each row, so that a run
    stopped early keeps what it measured)."""
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, columns)
        writer.writeheader()
        writer.writerows(rows)


def mean_of_last(returns: Sequence[float], count: int) -> float:
    """:return: The mean of the last ``count`` of ``returns`` (all of them when there are fewer): low for a run that
    falls back, where its last return alone can swing."""
    last = list(returns)[-count:]
    return sum(last) / len(last)


def each_once(names: Iterable[str]) -> str:
    """:return: ``names`` joined by ``"; "``, each once, in the order met (e.g. the processors of a table's runs)."""
    return "; ".join(dict.fromkeys(names))


def format_return(value: float) -> str:
    """Returns near 0 (Reacher's, Pusher's) keep two decimals, so that two runs do not print the same."""
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.2f}"


def hyperparams_file(algo: str, variant: str = "cpu") -> Path:
    """The package's file of ``variant`` (``sb3_fasttd3.zoo.VARIANTS``) for its algorithms, or rl_zoo3's for SB3's."""
    if algo in ALGORITHMS:
        return shipped_hyperparams_file(algo, variant)
    import rl_zoo3

    return Path(rl_zoo3.__file__).parent / "hyperparams" / f"{algo}.yml"


def load_hyperparams(algo: str, env_id: str, variant: str = "cpu") -> tuple[str, dict[str, Any]]:
    """
    The zoo-format entry for ``env_id`` (for MuJoCo ``-v5`` tasks the zoo may only have the
    ``-v4`` entry of the same task, which is then used).

    :return: The entry's name and its (unprocessed) hyperparameters
    """
    path = hyperparams_file(algo, variant)
    with open(path) as file:
        entries = yaml.safe_load(file)
    for name in (env_id, env_id.replace("-v5", "-v4")):
        if name in entries:
            return name, dict(entries[name])
    if algo in ("td3", "sac") and env_id.endswith("-v5"):
        # A MuJoCo task without a zoo entry: the algorithm's defaults, with TD3's MuJoCo exploration noise
        noise = dict(noise_type="normal", noise_std=0.1) if algo == "td3" else {}
        return f"{algo} defaults", dict(n_timesteps=1e6, policy="MlpPolicy", **noise)
    raise KeyError(f"No {algo} hyperparameters for {env_id} in {path}")


def to_constructor_kwargs(hyperparams: dict[str, Any], action_dim: int) -> dict[str, Any]:
    """Turn a zoo entry into algorithm arguments, as rl_zoo3 does for the keys MuJoCo entries use."""
    from rl_zoo3.utils import linear_schedule
    from torch import nn  # noqa: F401  (policy_kwargs strings may name activations)

    kwargs = {key: value for key, value in hyperparams.items() if key not in ("n_envs", "n_timesteps", "policy")}
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"])
    for key in ("learning_rate",):
        if isinstance(kwargs.get(key), str) and kwargs[key].startswith("lin_"):
            kwargs[key] = linear_schedule(kwargs[key][len("lin_") :])
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    noise_type = kwargs.pop("noise_type", None)
    noise_std = kwargs.pop("noise_std", None)
    if noise_type is not None:
        if noise_type.strip() != "normal":
            raise ValueError(f"Only normal action noise is supported here, got {noise_type}")
        kwargs["action_noise"] = NormalActionNoise(np.zeros(action_dim), noise_std * np.ones(action_dim))
    unsupported = {"normalize", "env_wrapper", "frame_stack", "vec_env_wrapper", "callback"} & kwargs.keys()
    if unsupported:
        raise ValueError(f"Zoo keys not supported by this benchmark: {sorted(unsupported)}")
    return kwargs


def make_env(
    env_id: str, n_envs: int, seed: int, threads: int, vec_env_cls: Any = None, vec_env_kwargs: dict | None = None
) -> Any:
    """
    A benchmark's env: ``envpool/<task>`` or ``playground/<task>`` as one batched env (EnvPool's workers limited to
    the torch threads; ``vec_env_cls`` does not apply), any other id through SB3's ``make_vec_env``.
    """
    if backend_task(env_id) is not None:
        env_kwargs = {"num_threads": threads} if env_id.startswith("envpool/") else {}
        return make_backend_env(env_id, n_envs, seed, env_kwargs)
    return make_vec_env(env_id, n_envs=n_envs, seed=seed, vec_env_cls=vec_env_cls, vec_env_kwargs=vec_env_kwargs)
