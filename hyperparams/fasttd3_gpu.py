"""FastTD3's paper-scale (GPU) hyperparameters as a module, for RL Zoo's ``-conf sb3_fasttd3.hyperparams.fasttd3_gpu``."""

from sb3_fasttd3.hyperparams import load

hyperparams = load("fasttd3_gpu.yml")
