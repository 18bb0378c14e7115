"""RL Zoo hyperparameter files of this package (installed as ``sb3_fasttd3.hyperparams``).

``fasttd3.yml`` / ``fastsac.yml``: CPU-tuned entries, the defaults of ``--algo fasttd3`` / ``--algo fastsac``;
``fasttd3_gpu.yml`` / ``fastsac_gpu.yml``: the paper-scale entries, also ``-conf sb3_fasttd3.hyperparams.fasttd3_gpu``
(or its short form ``sb3_fasttd3.hyperparams.gpu``) and ``-conf sb3_fasttd3.hyperparams.fastsac_gpu``;
``fasttd3_simbav2.yml`` / ``fasttd3_simbav2_gpu.yml``: FastTD3 with SimbaV2 networks, CPU-sized and the reference's
recipe, ``-conf sb3_fasttd3.hyperparams.fasttd3_simbav2`` / ``-conf sb3_fasttd3.hyperparams.fasttd3_simbav2_gpu``.
"""

from importlib.resources import files
from pathlib import Path
from typing import Any


def path(name: str) -> Path:
    """:return: The path of the shipped file ``name`` (e.g. ``"fasttd3.yml"``)."""
    return Path(str(files(__name__).joinpath(name)))


def load(name: str) -> dict[str, Any]:
    """:return: The entries of the shipped file ``name``, by env id."""
    import yaml

    return yaml.safe_load(path(name).read_text())
