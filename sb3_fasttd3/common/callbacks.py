"""Callbacks for long runs."""

import time

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_fasttd3.common.distributed import is_main_process


class ProgressLogCallback(BaseCallback):
    """
    Prints one line every ``interval_seconds`` of training, and one at its end: the elapsed time,
    the transitions collected and their rate, and the mean return of the recent episodes (SB3's
    ``ep_info_buffer``, filled by the ``Monitor`` wrapper or by tensor-step envs). It complements
    ``progress_bar=True``, and SB3's log tables, which come every ``log_interval`` episodes: with
    many parallel envs and long episodes, minutes apart. In a distributed run rank 0 alone prints
    (its own transitions and episodes).

    :param interval_seconds: Seconds between two lines
    :param verbose: Verbosity level (unused: the lines are the callback's purpose)
    """

    def __init__(self, interval_seconds: float = 60.0, verbose: int = 0):
        super().__init__(verbose)
        self.interval_seconds = interval_seconds
        self._start = self._last = 0.0
        self._start_timesteps = 0
        self._prints = True

    def _on_training_start(self) -> None:
        self._start = self._last = time.perf_counter()
        self._start_timesteps = self.num_timesteps
        self._prints = is_main_process()

    def _on_step(self) -> bool:
        now = time.perf_counter()
        if now - self._last >= self.interval_seconds:
            self._last = now
            if self._prints:
                print(self.progress_line(now), flush=True)
        return True

    def _on_training_end(self) -> None:
        if self._prints:
            print(self.progress_line(time.perf_counter()), flush=True)

    def progress_line(self, now: float) -> str:
        """:return: ``[elapsed] transitions (per second), return`` of the run so far."""
        elapsed = max(now - self._start, 1e-9)
        minutes, seconds = divmod(int(elapsed), 60)
        rate = (self.num_timesteps - self._start_timesteps) / elapsed
        episodes = list(self.model.ep_info_buffer or [])
        if episodes:
            returns = f"mean return {np.mean([info['r'] for info in episodes]):.1f} over the last {len(episodes)} episodes"
        else:
            returns = "no episode finished yet"
        return f"[{minutes:3d}:{seconds:02d}] {self.num_timesteps:,} transitions ({rate:,.0f}/s), {returns}"
