"""Sphinx configuration of the sb3-fasttd3 docs: sphinx-build -W --keep-going -b html docs docs/_build/html"""

import os
import sys

# The checkout's package (the installed one in CI, where they are the same)
sys.path.insert(0, os.path.abspath(".."))

from sb3_fasttd3.version import __version__

project = "sb3-fasttd3"
author = "sb3-fasttd3 contributors"
copyright = "sb3-fasttd3 contributors"
version = release = __version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "myst_parser",
]

# Pages are MyST markdown (guides, benchmarks, changelog) or reST (the API reference)
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]

# Markdown links to "#a-heading" resolve to the heading's anchor, as on GitHub
myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence"]

# The API reference: the reST :param: docstrings, members in source order, signatures with their types
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
# Optional backends: importing sb3_fasttd3 imports none of them, but keep the build independent of that
autodoc_mock_imports = ["envpool", "jax", "mujoco_playground", "rl_zoo3", "optuna"]

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-fasttd3 {release}"
html_static_path = []
