"""
pytest's setup of the test suite. The shared configurations, model factory and assertions are in
``tests/helpers.py``, the envs in ``tests/envs.py`` (plain modules: ``from tests.helpers import small_model``).
"""

import os

# Two torch threads under load on a 2-core machine can be many times slower than one
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch as th

th.set_num_threads(1)
