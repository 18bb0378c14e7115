"""RL Zoo integration: FastTD3 as ``--algo fasttd3`` of ``rl_zoo3.train``, ``enjoy``, ``record_video`` and ``-optimize``.

:func:`register` adds FastTD3 to rl_zoo3's tables. It runs automatically when rl_zoo3 is imported
(through the ``sb3_fasttd3_zoo_hook`` import hook installed with the package), or explicitly with
``python -m sb3_fasttd3.zoo train|enjoy|record_video ...``, which also works in editable installs.
"""

import inspect
import sys
from pathlib import Path

ALGO_NAME = "fasttd3"
#: The tuned hyperparameters, used when no ``-conf`` file is given
HYPERPARAMS_FILE = Path(__file__).resolve().parent.parent / "hyperparams" / "fasttd3.yml"


def register() -> None:
    """
    Add FastTD3 to the parts of rl_zoo3 that are loaded (idempotent): the ``ALGOS`` table, the
    Optuna sampler and converter tables, and ``ExperimentManager``'s default hyperparameter file.
    """
    from sb3_fasttd3 import FastTD3

    # A module can be in sys.modules while it is still being executed: look its tables up with getattr
    algos = getattr(sys.modules.get("rl_zoo3.utils"), "ALGOS", None)
    if algos is not None:
        algos.setdefault(ALGO_NAME, FastTD3)

    hyperparams_opt = sys.modules.get("rl_zoo3.hyperparams_opt")
    if hasattr(hyperparams_opt, "HYPERPARAMS_CONVERTER"):
        from sb3_fasttd3.zoo.hyperparams_opt import convert_fasttd3_params, sample_fasttd3_params

        hyperparams_opt.HYPERPARAMS_SAMPLER.setdefault(ALGO_NAME, sample_fasttd3_params)
        hyperparams_opt.HYPERPARAMS_CONVERTER.setdefault(ALGO_NAME, convert_fasttd3_params)

    experiment_manager = getattr(sys.modules.get("rl_zoo3.exp_manager"), "ExperimentManager", None)
    if experiment_manager is not None and not getattr(experiment_manager, "_fasttd3_defaults", False):
        _default_to_fasttd3_hyperparams(experiment_manager)


def _default_to_fasttd3_hyperparams(experiment_manager: type) -> None:
    """Make ``ExperimentManager`` read FastTD3's shipped hyperparameter file when no ``-conf`` is given."""
    original_init = experiment_manager.__init__
    signature = inspect.signature(original_init)

    def __init__(self, *args, **kwargs):
        bound = signature.bind(self, *args, **kwargs)
        if bound.arguments.get("algo") == ALGO_NAME and bound.arguments.get("config") is None:
            bound.arguments["config"] = str(HYPERPARAMS_FILE)
        original_init(*bound.args, **bound.kwargs)

    __init__.__doc__ = original_init.__doc__
    experiment_manager.__init__ = __init__
    experiment_manager._fasttd3_defaults = True
