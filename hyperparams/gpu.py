"""``-conf sb3_fasttd3.hyperparams.gpu``: FastTD3's paper-scale (GPU) hyperparameters (as ``fasttd3_gpu``)."""

from sb3_fasttd3.hyperparams.fasttd3_gpu import hyperparams

__all__ = ["hyperparams"]
