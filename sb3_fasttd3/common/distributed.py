"""
Data-parallel training on ``torch.distributed``: every rank steps its own envs into its own device
buffer, and the ranks keep one model. Gradients are averaged at every optimiser step (one
all-reduce of a flat bucket per network), the normalisers merge the statistics of all ranks' envs
(one all-gather per statistic update), and the networks start from rank 0's. Rank 0 alone logs and
saves.

Launched with ``torchrun``: the algorithms initialise the process group from its environment
(NCCL on GPUs, gloo on CPUs), or use one the script initialised itself.
"""

import atexit
import datetime
import os
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

import torch as th
import torch.distributed as dist
from stable_baselines3.common.logger import Logger

from sb3_fasttd3.common.normalization import Moments

if dist.is_available():
    # Imported before any process group exists: its functions take ``group=group.WORLD`` as a default argument, so
    # a first import after ``init_process_group`` (torch.optim imports it through torch._dynamo when the first
    # optimiser is built) holds the default group until the interpreter's shutdown, where ``destroy_process_group``
    # cannot free it and gloo's threads can abort the process ("terminate called without an active exception")
    import torch.distributed.nn

#: What torchrun sets for each rank
TORCHRUN_VARIABLES = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
#: Seconds a rank waits for the others in a collective before failing (when this package initialises the group)
TIMEOUT_VARIABLE = "SB3_FASTTD3_DISTRIBUTED_TIMEOUT"
DEFAULT_TIMEOUT_S = 300.0

T = TypeVar("T")


class DistributedError(RuntimeError):
    """A collective operation with the other ranks failed: usually another rank stopped or is unreachable."""


def launched_ranks() -> int:
    """:return: The ranks of this launch: the initialised process group's, else torchrun's ``WORLD_SIZE`` (1 without)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return int(os.environ.get("WORLD_SIZE", "1"))


def launch_rank() -> int:
    """:return: This process's rank in the initialised process group, else torchrun's ``RANK`` (0 without)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return int(os.environ.get("RANK", "0"))


def is_main_process() -> bool:
    """:return: Whether this process is rank 0 (or the only process): the one that logs and writes files."""
    return launch_rank() == 0


def rank_device(device: th.device | str, distributed: bool | str = "auto") -> th.device | str:
    """
    :return: ``device``, with a GPU of several-GPU launches pinned to the rank's local GPU (torchrun's
        ``LOCAL_RANK``): ``"auto"`` and ``"cuda"`` mean ``cuda:<local rank>`` there, as DDP expects
    """
    if distributed is False or launched_ranks() <= 1 or "LOCAL_RANK" not in os.environ:
        return device
    if str(device) in ("auto", "cuda") and th.cuda.is_available():
        local = th.device("cuda", int(os.environ["LOCAL_RANK"]) % th.cuda.device_count())
        th.cuda.set_device(local)
        return local
    return device


def init_process_group_from_torchrun(device: th.device, timeout_s: float | None = None) -> None:
    """
    Initialise the default process group from torchrun's environment: NCCL for a GPU device, gloo for the CPU.

    :param device: The training device of this rank
    :param timeout_s: Seconds a collective waits for the other ranks (default: ``$SB3_FASTTD3_DISTRIBUTED_TIMEOUT``,
        else 300)
    :raises ValueError: If a variable that torchrun sets is missing
    """
    missing = [name for name in TORCHRUN_VARIABLES if name not in os.environ and name != "LOCAL_RANK"]
    if missing:
        raise ValueError(
            f"WORLD_SIZE={os.environ.get('WORLD_SIZE')} asks for a distributed run, but {', '.join(missing)} "
            "are not set: launch with torchrun (torchrun --nproc_per_node=N script.py), or initialise the process "
            "group yourself (torch.distributed.init_process_group) before creating the model"
        )
    timeout_s = float(os.environ.get(TIMEOUT_VARIABLE, DEFAULT_TIMEOUT_S)) if timeout_s is None else timeout_s
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s))
    # A group left to the interpreter's shutdown can abort the process (gloo's worker threads outlive Python:
    # "terminate called without an active exception", exit code -6): destroy it while Python is still alive
    atexit.register(destroy_own_process_group)


def destroy_own_process_group() -> None:
    """Destroy the default process group, if still initialised (at exit, for the group this package created)."""
    if dist.is_initialized():
        dist.destroy_process_group()


class SingleProcess:
    """
    The one process of a run that is not data-parallel, with :class:`DataParallel`'s interface: the
    algorithms ask their ranks (``model._ranks``) to merge, average or gather, and a single process
    answers with its own values, without a collective or a host transfer.
    """

    rank = 0
    world_size = 1
    is_main = True

    def broadcast_(self, tensors: Iterable[th.Tensor]) -> None:
        """Nothing to broadcast: this process's values are the model's."""

    def average_gradients(self, parameters: Sequence[th.Tensor]) -> None:
        """Nothing to average: the gradients are this process's."""

    def merge_moments(self, moments: dict[str, Moments], values: th.Tensor) -> tuple[dict[str, Moments], th.Tensor]:
        """:return: ``moments`` and ``values`` as one rank's (``values`` with a leading dimension of 1)."""
        return moments, values.unsqueeze(0)

    def merge_step(
        self, moments: dict[str, Moments], maxima: th.Tensor, n_finished: int
    ) -> tuple[dict[str, Moments], th.Tensor, int]:
        """:return: This process's step statistics, unchanged (see :meth:`DataParallel.merge_step`)."""
        return moments, maxima, n_finished

    def gather_episodes(self, ep_info_buffer: deque, ep_success_buffer: deque, window: int) -> tuple[deque, deque]:
        """:return: This process's episode buffers, unchanged."""
        return ep_info_buffer, ep_success_buffer

    def record(self, logger: Logger, num_timesteps: int) -> None:
        """Nothing to log about ranks."""


class DataParallel:
    """
    The ranks of the default process group training one model together.

    Every collective is wrapped so that a rank that stopped (a crash, a kill, a diverged run) makes
    the others fail with :class:`DistributedError` (within the group's timeout) instead of hanging
    without a word.
    """

    def __init__(self) -> None:
        self.rank = dist.get_rank()
        self.world_size = dist.get_world_size()
        self.backend = dist.get_backend()

    @classmethod
    def detect(cls, distributed: bool | str, device: th.device) -> "DataParallel | SingleProcess":
        """
        :param distributed: ``"auto"``: train data-parallel in an initialised process group of several ranks, or
            in one initialised here from torchrun's environment (``WORLD_SIZE`` > 1); ``True``: the same, but
            fail without one; ``False``: a single-process run even inside a process group
        :param device: The training device of this rank (picks NCCL or gloo when the group is initialised here)
        :return: The data-parallel group, or :class:`SingleProcess` for a single-process run
        """
        if distributed is False:
            return SingleProcess()
        if not dist.is_available():
            if distributed is True:
                raise ValueError("distributed=True, but this PyTorch build has no torch.distributed")
            return SingleProcess()
        if device.type == "cuda" and device.index is not None:
            # NCCL's collectives of objects use the current device: this rank's own
            th.cuda.set_device(device)
        if not dist.is_initialized() and launched_ranks() > 1:
            init_process_group_from_torchrun(device)
        if not dist.is_initialized() or dist.get_world_size() == 1:
            if distributed is True:
                raise ValueError(
                    "distributed=True needs several ranks: launch with torchrun --nproc_per_node=N, or initialise "
                    "a process group (torch.distributed.init_process_group) of more than one rank first"
                )
            return SingleProcess()
        return cls()

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def _collective(self, what: str, operation: Callable[[], T]) -> T:
        try:
            return operation()
        except (RuntimeError, dist.DistBackendError) as error:
            raise DistributedError(
                f"Rank {self.rank} of {self.world_size}: {what} with the other ranks failed ({type(error).__name__}: "
                f"{error}). Another rank probably stopped (an error, a kill, or a callback that ended its training "
                "early) or cannot be reached; see its own output. Every rank must make the same calls in the same "
                f"order; a rank waits ${TIMEOUT_VARIABLE} seconds (default {DEFAULT_TIMEOUT_S:.0f}) for the others"
            ) from error

    def broadcast_(self, tensors: Iterable[th.Tensor]) -> None:
        """Give every rank rank 0's values of ``tensors`` (in place; once, at setup)."""
        for tensor in tensors:
            self._collective("broadcasting the initial parameters", lambda tensor=tensor: dist.broadcast(tensor, src=0))

    def average_gradients(self, parameters: Sequence[th.Tensor]) -> None:
        """
        Replace the gradients of ``parameters`` by their mean over the ranks: one all-reduce of all of them
        flattened into one bucket (parameters without a gradient are left out, the same ones on every rank).
        """
        grads = [p.grad for p in parameters if p.grad is not None]
        if not grads:
            return
        bucket = th.cat([grad.reshape(-1) for grad in grads])
        self._collective("averaging the gradients", lambda: dist.all_reduce(bucket))
        bucket.div_(self.world_size)
        offset = 0
        for grad in grads:
            grad.copy_(bucket[offset : offset + grad.numel()].view_as(grad))
            offset += grad.numel()

    def all_gather(self, vector: th.Tensor) -> th.Tensor:
        """:return: Every rank's ``vector`` (1-d, the same size on every rank), stacked in rank order: ``(world_size, n)``."""
        gathered = [th.empty_like(vector) for _ in range(self.world_size)]
        self._collective("gathering statistics", lambda: dist.all_gather(gathered, vector))
        return th.stack(gathered)

    def merge_moments(self, moments: dict[str, Moments], values: th.Tensor) -> tuple[dict[str, Moments], th.Tensor]:
        """
        One all-gather of this rank's moments of a batch and of further values.

        :param moments: This rank's moments, by name (the same names and shapes on every rank)
        :param values: Further values of this rank, 1-d
        :return: The moments of all ranks' batches together, and every rank's ``values`` ``(world_size, n)``:
            the same, to the bit, on every rank (each computes them from the same gathered numbers)
        """
        if not moments and values.numel() == 0:
            return {}, values.new_zeros(self.world_size, 0)
        parts = [values.double().reshape(-1)]
        for part in moments.values():
            parts += [part.count.reshape(1), part.mean.double().reshape(-1), part.var.double().reshape(-1)]
        rows = self.all_gather(th.cat(parts))  # [world_size, n], float64
        offset = values.numel()
        merged = {}
        for name, part in moments.items():
            size = part.mean.numel()
            means = rows[:, offset + 1 : offset + 1 + size].reshape(-1, *part.mean.shape)
            variances = rows[:, offset + 1 + size : offset + 1 + 2 * size].reshape(-1, *part.var.shape)
            merged[name] = Moments.pooled(rows[:, offset], means, variances)
            offset += 1 + 2 * size
        return merged, rows[:, : values.numel()].to(values.dtype)

    def merge_step(
        self, moments: dict[str, Moments], maxima: th.Tensor, n_finished: int
    ) -> tuple[dict[str, Moments], th.Tensor, int]:
        """
        A rollout step's statistics over all ranks, in one all-gather.

        :param moments: This rank's moments of the step's values, by name (as :meth:`merge_moments`)
        :param maxima: Values whose maximum over the ranks is wanted, 1-d
        :param n_finished: The number of this rank's episodes that ended at this step
        :return: The merged moments, the maxima over the ranks, and the number of episodes that ended on all
            ranks (so that every rank dumps its logs, which gathers the ranks' episode statistics, at the same step)
        """
        values = th.cat([maxima.float(), th.full((1,), float(n_finished), device=maxima.device)])
        moments, gathered = self.merge_moments(moments, values)
        return moments, gathered[:, :-1].max(dim=0).values, int(gathered[:, -1].sum())

    def all_gather_objects(self, value: Any) -> list[Any]:
        """:return: Every rank's ``value`` (any picklable object), in rank order."""
        gathered: list[Any] = [None] * self.world_size
        self._collective("gathering episode statistics", lambda: dist.all_gather_object(gathered, value))
        return gathered

    def gather_episodes(self, ep_info_buffer: deque, ep_success_buffer: deque, window: int) -> tuple[deque, deque]:
        """
        :param ep_info_buffer: This rank's SB3 episode-information buffer
        :param ep_success_buffer: This rank's SB3 episode-success buffer
        :param window: The episodes a rank's buffers keep (``stats_window_size``)
        :return: The episode buffers of all ranks together, each keeping ``window`` episodes per rank
        """
        gathered = self.all_gather_objects((list(ep_info_buffer), list(ep_success_buffer)))
        infos = deque((info for infos, _ in gathered for info in infos), maxlen=window * self.world_size)
        successes = deque((success for _, successes in gathered for success in successes), maxlen=window * self.world_size)
        return infos, successes

    def record(self, logger: Logger, num_timesteps: int) -> None:
        """Log the number of ranks and the transitions collected by all of them."""
        logger.record("time/ranks", self.world_size)
        logger.record("time/total_timesteps_all_ranks", num_timesteps * self.world_size)
