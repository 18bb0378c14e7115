"""RL Zoo integration: FastTD3 and FastSAC as ``--algo fasttd3`` / ``--algo fastsac`` of ``rl_zoo3.train``,
``enjoy``, ``record_video`` and ``-optimize``.

:func:`register` adds the algorithms to rl_zoo3's tables. It runs automatically when rl_zoo3 is imported
(through the ``sb3_fasttd3_zoo_hook`` import hook installed with the package), or explicitly with
``python -m sb3_fasttd3.zoo train|enjoy|record_video ...``, which also works in editable installs.

Batched backends are reached through env-id prefixes: ``--env envpool/T1JoystickFlatTerrain-v1``
or ``--env playground/CheetahRun`` make the zoo create one batched VecEnv of ``n_envs`` envs
(``env_kwargs`` go to :func:`~sb3_fasttd3.envs.envpool.make_envpool_env` or
:func:`~sb3_fasttd3.envs.playground.make_playground_env`) instead of ``n_envs`` gymnasium envs.

Under ``torchrun`` (data-parallel training, see docs/guide/distributed.md), the ranks other than 0
run the zoo's experiment in a temporary folder deleted at exit, without TensorBoard, checkpoints or
evaluations: the run's folder, logs and model are rank 0's alone.
"""

import atexit
import inspect
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

from sb3_fasttd3 import hyperparams
from sb3_fasttd3.common.distributed import is_main_process, launch_rank, launched_ranks
from sb3_fasttd3.envs import make_envpool_env, make_playground_env

#: The ``--algo`` names of the package's algorithms
ALGORITHMS = ("fasttd3", "fastsac")
#: Env-id prefix -> the function that makes a batched VecEnv of that backend (which imports it when called)
BACKENDS = {"envpool": make_envpool_env, "playground": make_playground_env}


#: The shipped hyperparameter files of each algorithm, by variant: ``"cpu"`` (tuned on a 2-core CPU, the
#: default of ``--algo``), ``"gpu"`` (paper scale), and FastTD3 with SimbaV2 networks on either
VARIANTS = {"fasttd3": ("cpu", "gpu", "simbav2", "simbav2_gpu"), "fastsac": ("cpu", "gpu")}


def hyperparams_file(algo: str = "fasttd3", variant: str = "cpu") -> Path:
    """
    :param variant: One of ``VARIANTS[algo]``
    :return: ``hyperparams/<algo>.yml`` for ``"cpu"`` (used when no ``-conf`` is given), else ``<algo>_<variant>.yml``
    """
    if variant not in VARIANTS.get(algo, ()):
        raise ValueError(f"No {variant!r} hyperparameters for {algo!r}: the shipped files are {VARIANTS}")
    return hyperparams.path(f"{algo}.yml" if variant == "cpu" else f"{algo}_{variant}.yml")


#: FastTD3's tuned and paper-scale files
HYPERPARAMS_FILE, GPU_HYPERPARAMS_FILE = hyperparams_file("fasttd3"), hyperparams_file("fasttd3", "gpu")


def algorithm_classes() -> dict[str, type]:
    """:return: The algorithm class of each ``--algo`` name."""
    from sb3_fasttd3 import FastSAC, FastTD3

    return {"fasttd3": FastTD3, "fastsac": FastSAC}


class TunedEntry(NamedTuple):
    """A shipped hyperparameter entry, ready to use: ``FastTD3(entry.policy, env, **entry.kwargs)``."""

    policy: str
    n_envs: int
    n_timesteps: int
    kwargs: dict[str, Any]


def tuned_hyperparameters(env_id: str, variant: str = "cpu", algo: str = "fasttd3") -> TunedEntry:
    """
    The entry for ``env_id`` of the file :func:`hyperparams_file` names, with its ``policy_kwargs``
    string evaluated as RL Zoo does.

    :raises KeyError: If the file has no entry for ``env_id``, listing the ones it has
    """
    from torch import nn

    path = hyperparams_file(algo, variant)
    entries = hyperparams.load(path.name)
    if env_id not in entries:
        raise KeyError(f"No {algo} hyperparameters for {env_id!r} in {path}; entries: {sorted(entries)}")
    kwargs = dict(entries[env_id])
    policy, n_envs, n_timesteps = kwargs.pop("policy"), kwargs.pop("n_envs", 1), int(float(kwargs.pop("n_timesteps")))
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], {"dict": dict, "nn": nn})
    return TunedEntry(policy, n_envs, n_timesteps, kwargs)


def backend_task(env_id: str) -> tuple[str, str] | None:
    """:return: ``(backend, task)`` for an id such as ``envpool/Humanoid-v5``, else None."""
    prefix, separator, task = env_id.partition("/")
    return (prefix, task) if separator and prefix in BACKENDS else None


def make_backend_env(env_id: str, n_envs: int, seed: int, env_kwargs: dict[str, Any] | None = None):
    """One batched VecEnv of ``n_envs`` envs for a prefixed env id (see :data:`BACKENDS`)."""
    backend, task = backend_task(env_id)  # type: ignore[misc]
    return BACKENDS[backend](task, n_envs=n_envs, seed=seed, **(env_kwargs or {}))


def _batched_backend_only(**kwargs):
    raise RuntimeError(
        "Envs of the envpool/ and playground/ prefixes are batched: create them with "
        "sb3_fasttd3.zoo.make_backend_env (RL Zoo does so once sb3_fasttd3.zoo.register() ran)"
    )


def _register_backend_ids(argv: list[str]) -> None:
    """Register the prefixed env ids named on the command line, so that the zoo's registry check accepts them."""
    import gymnasium as gym

    values = [argv[i + 1] for i, arg in enumerate(argv[:-1]) if arg in ("--env", "--eval-env")]
    values += [arg.split("=", 1)[1] for arg in argv if arg.startswith(("--env=", "--eval-env="))]
    for env_id in values:
        if backend_task(env_id) and env_id not in gym.registry:
            gym.register(id=env_id, entry_point=_batched_backend_only)


def register() -> None:
    """
    Add the algorithms to the parts of rl_zoo3 that are loaded (idempotent): the ``ALGOS`` table, the
    Optuna sampler and converter tables, and ``ExperimentManager``'s default hyperparameter files.
    """
    # A module can be in sys.modules while it is still being executed: look its tables up with getattr
    utils = sys.modules.get("rl_zoo3.utils")
    algos = getattr(utils, "ALGOS", None)
    if algos is not None:
        for name, algorithm in algorithm_classes().items():
            algos.setdefault(name, algorithm)
        _register_backend_ids(sys.argv)
    create_test_env = getattr(utils, "create_test_env", None)
    if create_test_env is not None and not getattr(create_test_env, "_fasttd3_backends", False):
        utils.create_test_env = _with_backends_for_test_envs(create_test_env)

    hyperparams_opt = sys.modules.get("rl_zoo3.hyperparams_opt")
    if hasattr(hyperparams_opt, "HYPERPARAMS_CONVERTER"):
        from sb3_fasttd3.zoo.hyperparams_opt import CONVERTERS, SAMPLERS

        for name in ALGORITHMS:
            hyperparams_opt.HYPERPARAMS_SAMPLER.setdefault(name, SAMPLERS[name])
            hyperparams_opt.HYPERPARAMS_CONVERTER.setdefault(name, CONVERTERS[name])

    experiment_manager = getattr(sys.modules.get("rl_zoo3.exp_manager"), "ExperimentManager", None)
    if experiment_manager is not None and not getattr(experiment_manager, "_fasttd3_defaults", False):
        _default_to_shipped_hyperparams(experiment_manager)


def _with_backends_for_test_envs(create_test_env):
    """``rl_zoo3.create_test_env`` (enjoy, record_video) that makes prefixed ids with their batched backend."""

    def wrapped(env_id: str, n_envs: int = 1, *args, **kwargs):
        if backend_task(env_id) is None:
            return create_test_env(env_id, n_envs, *args, **kwargs)
        return make_backend_env(env_id, n_envs, seed=kwargs.get("seed", 0), env_kwargs=kwargs.get("env_kwargs"))

    wrapped._fasttd3_backends = True  # type: ignore[attr-defined]
    return wrapped


def _default_to_shipped_hyperparams(experiment_manager: type) -> None:
    """
    Make ``ExperimentManager`` read the algorithm's shipped hyperparameter file when no ``-conf`` is
    given, and create the envs of prefixed ids with their batched backend.
    """
    original_init = experiment_manager.__init__
    signature = inspect.signature(original_init)
    original_create_envs = experiment_manager.create_envs

    def __init__(self, *args, **kwargs):
        bound = signature.bind(self, *args, **kwargs)
        algo = bound.arguments.get("algo")
        if algo in ALGORITHMS and bound.arguments.get("config") is None:
            bound.arguments["config"] = str(hyperparams_file(algo))
        if algo in ALGORITHMS and launched_ranks() > 1 and not is_main_process():
            # Rank 0 alone writes the run's folder, TensorBoard logs, checkpoints and evaluations
            scratch = tempfile.mkdtemp(prefix=f"sb3_fasttd3_rank{launch_rank()}_")
            atexit.register(shutil.rmtree, scratch, ignore_errors=True)
            bound.arguments.update(log_folder=scratch, tensorboard_log="", verbose=0, save_freq=-1, eval_freq=-1)
        original_init(*bound.args, **bound.kwargs)

    def create_envs(self, n_envs: int, eval_env: bool = False, no_log: bool = False):
        if backend_task(self.env_name.gym_id) is None:
            return original_create_envs(self, n_envs, eval_env, no_log)
        env_kwargs = self.eval_env_kwargs if eval_env else self.env_kwargs
        # Evaluation envs get other seeds than the training envs
        seed = self.seed + (10_000 if eval_env else 0)
        return make_backend_env(self.env_name.gym_id, n_envs, seed, env_kwargs)

    __init__.__doc__ = original_init.__doc__
    create_envs.__doc__ = original_create_envs.__doc__
    experiment_manager.__init__ = __init__
    experiment_manager.create_envs = create_envs
    experiment_manager._fasttd3_defaults = True
