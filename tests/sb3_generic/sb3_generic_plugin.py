"""
Pytest plugin that runs Stable-Baselines3's own tests, unmodified from SB3's source distribution, with
FastTD3 in TD3's place and FastSAC in SAC's (loaded with ``-p sb3_generic_plugin``, see ``run.py``).

- Substitution: ``stable_baselines3.TD3`` and ``stable_baselines3.SAC`` are replaced when the plugin is
  imported, before pytest imports SB3's test modules, so their ``from stable_baselines3 import SAC, TD3``
  (and the parametrizations built from those names) get this package's algorithms.
- Batch size: SB3's tests are sized for SB3's default ``batch_size=256`` (TD3's and SAC's); with the package's
  default of 32768 a ``learn(128)`` takes a minute on one CPU core instead of two seconds, and the run hours. So the
  substitutes are FastTD3 and FastSAC with that one default changed to 256 (a test's own ``batch_size`` still
  applies); ``SB3_GENERIC_BATCH_SIZE=package`` keeps the package's default, another number sets it.
  No other argument is adapted: the TD3/SAC arguments SB3's tests pass (``action_noise``, ``policy_delay``,
  ``train_freq``, ``gradient_steps``, ``learning_starts``, ``ent_coef``...) have the same names here.
- Selection: a test applies when one of its parameters is FastTD3 or FastSAC (``model_class=TD3``...) or the
  string ``"td3"`` / ``"sac"``, or when it has no algorithm parameter and its code names ``TD3`` or ``SAC``
  (``test_sac``...). The other tests (PPO, DQN, DDPG...) are deselected: they do not involve this package.
- ``NOT_APPLICABLE``: the tests that apply by that rule but test what FastTD3/FastSAC do not have by design,
  each with its reason; they are reported as skipped with that reason (``SB3_GENERIC_RUN_NOT_APPLICABLE=1`` runs
  them anyway, to see how each fails).
"""

import inspect
import os
import re
import types
from typing import Any

import pytest
import stable_baselines3
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_fasttd3 import FastSAC, FastTD3


def with_batch_size(algorithm: type[BaseAlgorithm], batch_size: int) -> type[BaseAlgorithm]:
    """:return: A subclass of ``algorithm``, of the same name, whose default ``batch_size`` is ``batch_size``."""

    def __init__(self: Any, *args: Any, batch_size: int = batch_size, **kwargs: Any) -> None:
        algorithm.__init__(self, *args, batch_size=batch_size, **kwargs)

    namespace = {"__init__": __init__, "__module__": __name__, "__doc__": algorithm.__doc__}
    return type(algorithm.__name__, (algorithm,), namespace)


BATCH_SIZE = os.environ.get("SB3_GENERIC_BATCH_SIZE", "256")
if BATCH_SIZE == "package":
    TD3, SAC = FastTD3, FastSAC
else:
    TD3, SAC = with_batch_size(FastTD3, int(BATCH_SIZE)), with_batch_size(FastSAC, int(BATCH_SIZE))
stable_baselines3.TD3 = TD3  # type: ignore[misc]
stable_baselines3.SAC = SAC  # type: ignore[misc]
OURS = (FastTD3, FastSAC)
SUBSTITUTED_NAMES = {"TD3", "SAC"}

IMAGES = "image observations are refused (UnsupportedSpaceError): the networks are MLPs on flat observations"
GSDE = "use_sde=True (gSDE) is refused: FastSAC explores with its Gaussian policy's own samples"
HER = "HerReplayBuffer is refused: the replay buffer is DeviceReplayBuffer (or a subclass), on the training device"
NO_TARGET_ACTOR = "reads model.actor_target: FastTD3 has no target actor by design (target actions: online actor + smoothing)"

#: ``module::test[parameters]`` patterns (``*``: anything) -> why those tests do not apply to FastTD3/FastSAC
NOT_APPLICABLE = {
    # Image observations (FakeImageEnv, CnnPolicy, SimpleMultiObsEnv's "img" key)
    "test_cnn.py::*": IMAGES,
    "test_save_load.py::test_save_load_env_cnn*": IMAGES,
    "test_save_load.py::test_save_load_policy[*CnnPolicy*]": IMAGES,
    "test_dict_env.py::test_dict_spaces*": IMAGES + " (SimpleMultiObsEnv's Dict has an image key)",
    "test_dict_env.py::test_multiprocessing*": IMAGES + " (SimpleMultiObsEnv's Dict has an image key)",
    "test_dict_env.py::test_dict_vec_framestack*": IMAGES + " (SimpleMultiObsEnv's Dict has an image key)",
    "test_dict_env.py::test_vec_normalize*": IMAGES + " (SimpleMultiObsEnv's Dict has an image key)",
    # gSDE
    "test_sde.py::*": GSDE,
    "test_spaces.py::test_sde_multi_dim": GSDE,
    "test_save_load.py::test_save_load_policy[True-*]": GSDE,
    "test_run.py::test_offpolicy_multi_env[FastSAC]": GSDE + " (the test passes use_sde=True, sde_sample_freq=4 to SAC)",
    # SB3's replay buffer classes and layout
    "test_her.py::*": HER,
    "test_vec_normalize.py::test_her_normalization": HER,
    "test_n_step_replay.py::*": (
        "tests SB3's NStepReplayBuffer / ReplayBuffer classes (their type, their warnings, their refusal of Dict "
        "observations): the device buffer computes n-step returns at sample time (also for Dict observations), "
        "is allocated by learn(), and SB3's buffer classes are refused"
    ),
    "test_save_load.py::test_save_load_replay_buffer*": (
        "reads SB3's numpy ReplayBuffer layout (observations array, timeouts, extend()) and forces "
        "model.device='cuda' without CUDA: the device buffer keeps per-env rings of tensors and moves them to model.device"
    ),
    "test_save_load.py::test_warn_buffer[True-*]": (
        "expects SB3's warning that its memory-optimised buffer truncates the last trajectory on a new learn(): "
        "the device buffer (either optimize_memory_usage) ends interrupted episodes itself, bootstrapping from their "
        "latest observation, and loses nothing"
    ),
    "test_save_load.py::test_no_resource_warning": (
        "calls save_replay_buffer() on a model that never learned: the replay buffer is allocated by learn() (a model "
        "loaded to evaluate reserves no buffer memory), so there is none to save"
    ),
    "test_callbacks.py::test_callbacks_can_cancel_runs[*FastSAC*]": (
        "buffer_size=1: the device buffer needs n_steps + 2 slots per env (a slot of its own for the final "
        "observation of an episode and for the latest observation) and refuses less with a ValueError"
    ),
    # The networks' own calling conventions
    "test_gae.py::test_infinite_horizon[*FastSAC]": (
        "calls model.critic(obs, model.actor(obs))[0].item() on raw observations: the C51 critic returns logits over "
        "its support and the networks take normalised observations (tests/test_sb3_parity.py runs the same check "
        "with model.critic.q_values)"
    ),
    "test_tensorboard.py::test_tensorboard[*]": (
        "expects the default run folder TD3_1 / SAC_1: the default tb_log_name is the algorithm's name, FastTD3 / "
        "FastSAC (tests/test_sb3_parity.py runs the same sequence of learn() calls with those names)"
    ),
    # No target actor
    "test_train_eval_mode.py::test_td3_train_with_batch_norm": NO_TARGET_ACTOR,
    "test_train_eval_mode.py::test_offpolicy_collect_rollout_batch_norm[FastTD3]": NO_TARGET_ACTOR,
    "test_train_eval_mode.py::test_predict_with_dropout_batch_norm[Pendulum-v1-FastTD3]": NO_TARGET_ACTOR,
}


def _names(code: types.CodeType) -> set[str]:
    """:return: The global names a function's code (and the code nested in it) reads."""
    names = set(code.co_names)
    for constant in code.co_consts:
        if isinstance(constant, types.CodeType):
            names |= _names(constant)
    return names


def applies(item: pytest.Item) -> bool:
    """:return: Whether an SB3 test involves TD3 or SAC (then it runs with FastTD3 or FastSAC)."""
    params = getattr(getattr(item, "callspec", None), "params", {})
    algorithms = [value for value in params.values() if inspect.isclass(value) and issubclass(value, BaseAlgorithm)]
    if algorithms:
        return all(issubclass(value, OURS) for value in algorithms)
    if any(isinstance(value, str) and value.upper() in SUBSTITUTED_NAMES for value in params.values()):
        return True  # (test_tensorboard's model_name="sac")
    function = getattr(item, "function", None)
    return function is not None and bool(_names(function.__code__) & SUBSTITUTED_NAMES)


def not_applicable_reason(item: pytest.Item) -> str | None:
    """:return: The reason of the first :data:`NOT_APPLICABLE` pattern that matches a test, if any."""
    path, _, name = item.nodeid.partition("::")
    test = f"{path.rsplit('/', 1)[-1]}::{name}"
    for pattern, reason in NOT_APPLICABLE.items():
        if re.fullmatch(".*".join(map(re.escape, pattern.split("*"))), test):
            return reason
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    selected, deselected = [], []
    for item in items:
        (selected if applies(item) else deselected).append(item)
    run_all = os.environ.get("SB3_GENERIC_RUN_NOT_APPLICABLE") == "1"
    for item in selected:
        reason = not_applicable_reason(item)
        if reason is not None and not run_all:
            item.add_marker(pytest.mark.skip(reason=f"not applicable: {reason}"))
    if deselected:
        config.hook.pytest_deselected(items=deselected)
    items[:] = selected


def pytest_configure(config: pytest.Config) -> None:
    installed = os.path.realpath(stable_baselines3.__file__)
    if installed.startswith(os.path.realpath(config.rootpath) + os.sep):
        raise pytest.UsageError(
            f"stable_baselines3 is imported from the sdist's sources ({installed}), not the installed package: "
            "unpack only its tests/ and pyproject.toml (run.py does)"
        )


def pytest_report_header(config: pytest.Config) -> str:
    return (
        f"sb3_generic_plugin: the tests of stable_baselines3 {stable_baselines3.__version__} "
        f"({stable_baselines3.__file__}) with TD3 -> {FastTD3.__module__}.FastTD3, "
        f"SAC -> {FastSAC.__module__}.FastSAC, default batch_size: {BATCH_SIZE}"
    )
