"""FastTD3 + SimbaV2 sized for a CPU, for RL Zoo's ``-conf sb3_fasttd3.hyperparams.fasttd3_simbav2``."""

from sb3_fasttd3.hyperparams import load

hyperparams = load("fasttd3_simbav2.yml")
