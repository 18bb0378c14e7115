"""Types shared by the algorithms, the buffer and the envs."""

import torch as th

#: Observations as device tensors: one tensor, or one per key of a Dict observation space
TensorObs = th.Tensor | dict[str, th.Tensor]

#: Key under which the observation of a non-Dict space is kept where every space is handled as a dict of parts
BOX_KEY = "observation"
