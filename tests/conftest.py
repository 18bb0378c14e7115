import os

# Two torch threads under load on a 2-core machine can be many times slower than one
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch as th

th.set_num_threads(1)
