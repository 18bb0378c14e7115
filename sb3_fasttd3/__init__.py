from sb3_fasttd3.fastsac import FastSAC
from sb3_fasttd3.fasttd3 import FastTD3
from sb3_fasttd3.version import __version__

__all__ = ["FastSAC", "FastTD3", "__version__"]
