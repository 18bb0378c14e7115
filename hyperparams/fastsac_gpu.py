"""FastSAC's paper-scale (GPU) hyperparameters as a module, for RL Zoo's ``-conf sb3_fasttd3.hyperparams.fastsac_gpu``."""

from sb3_fasttd3.hyperparams import load

hyperparams = load("fastsac_gpu.yml")
