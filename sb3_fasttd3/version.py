"""The package version, read from ``version.txt`` (a leaf module: the algorithms record it in their checkpoints)."""

from importlib.resources import files

__version__ = files("sb3_fasttd3").joinpath("version.txt").read_text().strip()
