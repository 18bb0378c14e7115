"""Run inside a fresh venv with only ``pip install .``: every public module imports (but those that need an
extra) and the helpers the examples use work. Run by tests/test_install.py; stdlib and the package only.

    python tests/installed_check.py
"""

import importlib
import pkgutil
import tempfile
from pathlib import Path

#: Modules that need an extra, and the extra
NEEDS_EXTRA = {"sb3_fasttd3.zoo.hyperparams_opt": "zoo"}


def main() -> None:
    import sb3_fasttd3

    modules = ["sb3_fasttd3_zoo_hook"] + [
        info.name for info in pkgutil.walk_packages(sb3_fasttd3.__path__, "sb3_fasttd3.") if not info.name.endswith("__main__")
    ]
    imported = []
    for name in modules:
        if name in NEEDS_EXTRA:
            continue
        importlib.import_module(name)
        imported.append(name)
    assert "sb3_fasttd3.common.off_policy_algorithm" in imported and "sb3_fasttd3.hyperparams.gpu" in imported, imported

    # The helpers of the examples and the quick start
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_fasttd3 import FastTD3
    from sb3_fasttd3.common.callbacks import ProgressLogCallback
    from sb3_fasttd3.common.evaluation import evaluate_batched
    from sb3_fasttd3.envs import BatchedPendulumEnv
    from sb3_fasttd3.hyperparams import load
    from sb3_fasttd3.zoo import VARIANTS, hyperparams_file, tuned_hyperparameters

    for algo, variants in VARIANTS.items():
        for variant in variants:
            for env_id in load(hyperparams_file(algo, variant).name):
                tuned_hyperparameters(env_id, variant, algo=algo)
    entry = tuned_hyperparameters("Pendulum-v1")
    model = FastTD3(entry.policy, make_vec_env("Pendulum-v1", n_envs=2), **{**entry.kwargs, "batch_size": 64})
    model.learn(200, callback=ProgressLogCallback(interval_seconds=0.0))
    with tempfile.TemporaryDirectory() as folder:
        model.save(Path(folder) / "model.zip")
        FastTD3.load(Path(folder) / "model.zip").predict(make_vec_env("Pendulum-v1").reset())
    evaluate_batched(model, BatchedPendulumEnv(4, max_episode_steps=20))
    print(f"imported {len(imported)} modules; helpers work (extras: none)")


if __name__ == "__main__":
    main()
