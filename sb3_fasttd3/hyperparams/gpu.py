"""The paper-scale (GPU) hyperparameters as a module, for RL Zoo's ``-conf sb3_fasttd3.hyperparams.gpu``."""

from pathlib import Path

import yaml

with open(Path(__file__).with_name("fasttd3_gpu.yml")) as file:
    hyperparams = yaml.safe_load(file)
