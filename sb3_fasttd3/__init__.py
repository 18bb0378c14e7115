import os

# Read version from file (before importing the algorithms, which record it in checkpoints)
version_file = os.path.join(os.path.dirname(__file__), "version.txt")
with open(version_file) as file_handler:
    __version__ = file_handler.read().strip()

from sb3_fasttd3.fasttd3 import FastTD3  # noqa: E402

__all__ = ["FastTD3", "__version__"]
