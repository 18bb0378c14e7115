"""
Training statistics and health checks in one place: what a gradient step and a rollout step record
(accumulated on the device, read once per log dump or every ``CHECK_INTERVAL`` updates), and the checks
that stop a run gone non-finite or warn about a value support too small for the task's returns.
"""

import warnings
from collections.abc import Callable

import torch as th
from stable_baselines3.common.logger import Logger
from torch import nn

from sb3_fasttd3.common.diagnostics import EpisodeValueTracker
from sb3_fasttd3.common.health import (
    CHECK_INTERVAL,
    SUPPORT_CLIPPED_LIMIT,
    SUPPORT_CLIPPED_WARNING,
    TrainingDivergedError,
    TrainingHealth,
    non_finite_parameters,
)
from sb3_fasttd3.common.utils import DeviceMeans

#: Gradient steps a logging window needs before the share of clipped target mass is judged
MIN_UPDATES_JUDGED = 100


class TrainingMonitor:
    """
    The training statistics logged under ``train/`` and the checks run on them.

    :param algorithm: The algorithm's name, for messages
    :param n_envs: Number of envs (the per-env episode value tracker)
    :param gamma: Discount factor (the realised discounted returns)
    :param device: Where the statistics accumulate
    :param strict_support: Stop training (``TrainingDivergedError``) when most of the critic targets' mass falls
        outside the support, instead of warning once when more than ``SUPPORT_CLIPPED_WARNING`` of it does
    :param n_updates: The gradient steps already made (a loaded model's): the first check is ``CHECK_INTERVAL`` later
    """

    def __init__(
        self, algorithm: str, n_envs: int, gamma: float, device: th.device, strict_support: bool = False, n_updates: int = 0
    ):
        self.algorithm = algorithm
        self.strict_support = strict_support
        self.statistics = DeviceMeans()
        self.episode_values = EpisodeValueTracker(n_envs, gamma, device)
        self.health = TrainingHealth(device)
        self.next_check = n_updates + CHECK_INTERVAL
        self.warned_about_support = False

    def record(self, n_updates: int, **values: th.Tensor) -> bool:
        """
        Add a gradient step's losses and statistics (0-d tensors) to the means logged under ``train/``, and
        note non-finite losses on the device.

        :return: Whether a health check is due (every ``CHECK_INTERVAL`` updates)
        """
        self.statistics.add(**values)
        self.health.record(n_updates, **{name: value for name, value in values.items() if name.endswith("_loss")})
        if n_updates < self.next_check:
            return False
        self.next_check = n_updates + CHECK_INTERVAL
        return True

    def record_episodes(self, values: th.Tensor, rewards: th.Tensor, ended: th.Tensor) -> None:
        """Add the critic's start values and the realised discounted returns of the episodes that just ended."""
        with th.no_grad():
            start_values, returns, n_ended = self.episode_values.step(values, rewards, ended)
        self.statistics.add_weighted("q_episode_start", start_values, n_ended)
        self.statistics.add_weighted("discounted_return", returns, n_ended)

    def check(
        self, n_updates: int, networks: dict[str, nn.Module], support: Callable[[], str], last_checkpoint: str | None
    ) -> None:
        """
        :param n_updates: The gradient steps made so far
        :param networks: The networks whose parameters must stay finite, by name
        :param support: Gives the critics' support in words (for the messages; read only when one is written)
        :param last_checkpoint: The file the last save wrote, if any (named when training stops)
        :raises TrainingDivergedError: If a loss or a parameter went non-finite (naming which, the first update at
            which a loss did, and the last checkpoint); with ``strict_support``, if the critic targets fell mostly
            outside the support
        """
        problems = [f"the {name.replace('_', ' ')} became NaN or infinite at update {update}" for name, update in
                    self.health.first_non_finite().items()]  # fmt: skip
        parameters = non_finite_parameters(networks)
        if parameters:
            problems.append(f"non-finite parameters: {parameters}")
        checkpoint = f"last checkpoint saved: {last_checkpoint}" if last_checkpoint else "no checkpoint was saved"
        if problems:
            raise TrainingDivergedError(
                f"{self.algorithm} stopped training at update {n_updates}: {'; '.join(problems)} ({checkpoint}). "
                "Usual causes: a learning rate too high, rewards of very large magnitude (normalize_reward=True), "
                "observations with extreme values"
            )
        if not self.strict_support or self.statistics.count("q_mean") < MIN_UPDATES_JUDGED:
            return
        means = self.statistics.means()
        for end in ("below", "above"):
            clipped = means.get(f"target_mass_{end}_support", 0.0)
            if clipped > SUPPORT_CLIPPED_LIMIT:
                raise TrainingDivergedError(
                    f"{self.algorithm} stopped training at update {n_updates}: {clipped:.0%} of the critic targets' "
                    f"mass fell {end} the support {support()} over the last {self.statistics.count('q_mean')} updates "
                    f"({checkpoint}). The support is too small for this task's returns: {_support_advice(end)}"
                )

    def dump(self, logger: Logger, state_statistics: dict[str, th.Tensor], support: Callable[[], str]) -> None:
        """
        Record the means of the logging window that ends here under ``train/`` (one host transfer), and warn
        once per model when more than ``SUPPORT_CLIPPED_WARNING`` of the critic targets' mass was clipped to the
        support's ends over the window.

        :param logger: The model's logger
        :param state_statistics: Statistics of the current training state (0-d tensors)
        :param support: Gives the critics' support in words (for the warning)
        """
        self.statistics.add(**state_statistics)
        n_updates = self.statistics.count("q_mean")
        means = self.statistics.pop()
        if "target_mass_below_support" in means:
            below, above = means["target_mass_below_support"], means["target_mass_above_support"]
            means["target_mass_clipped"] = below + above
            if not self.warned_about_support and n_updates >= MIN_UPDATES_JUDGED and below + above > SUPPORT_CLIPPED_WARNING:
                self.warned_about_support = True
                end = "below" if below > above else "above"
                warnings.warn(
                    f"{self.algorithm}: {below + above:.0%} of the critic targets' mass fell outside the support "
                    f"{support()} over the last {n_updates} updates ({below:.0%} below, {above:.0%} above) and was "
                    f"clipped to its ends, so the critics cannot represent the returns: {_support_advice(end)}. "
                    "(Warned once per model; train/target_mass_clipped logs the share.)"
                )
        for name, value in means.items():
            logger.record(f"train/{name}", value)


def _support_advice(end: str) -> str:
    """:return: What to change when the critic targets fall ``end`` (``"below"``/``"above"``) the support."""
    bound = "v_min" if end == "below" else "v_max"
    return (
        f"use v_min='auto', v_max='auto' (the support then fits the rewards seen), or widen {bound} to the range of "
        "the discounted returns, or scale the rewards (normalize_reward=True)"
    )
