"""FastTD3 + SimbaV2 at paper scale (GPU), for RL Zoo's ``-conf sb3_fasttd3.hyperparams.fasttd3_simbav2_gpu``."""

from sb3_fasttd3.hyperparams import load

hyperparams = load("fasttd3_simbav2_gpu.yml")
