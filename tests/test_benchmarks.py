"""
The benchmark tools: ``plot.py``'s threshold tables against values worked out by hand, and a
tiny run of ``update_throughput.py``.
"""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
from torch.utils import flop_counter

from sb3_fasttd3.common import fused

BENCHMARKS = Path(__file__).parents[1] / "benchmarks"


def load_benchmark(name: str):
    sys.path.insert(0, str(BENCHMARKS))  # the benchmarks import their shared helpers
    try:
        spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(BENCHMARKS))
    return module


plot = load_benchmark("plot")


def run(returns: list[float]) -> dict[str, np.ndarray]:
    """A run evaluated every 60 s, 1000 transitions per 60 s."""
    seconds = 60.0 * np.arange(len(returns))
    return {
        "wall_clock_s": seconds,
        "transitions": seconds / 60 * 1000,
        "gradient_steps": seconds,
        "eval_return_mean": np.array(returns, dtype=float),
        "eval_return_std": np.zeros(len(returns)),
    }


def table_row(runs: list[dict[str, np.ndarray]]) -> list[str]:
    table = plot.threshold_table("Hopper-v5", {"fasttd3": runs})  # thresholds 2000, 3000
    return [cell.strip() for cell in table.splitlines()[2].strip("|").split("|")]


def test_first_time_reaching():
    returns = run([0, 1500, 2500, 1800, 3200])
    assert plot.first_time_reaching(returns, 2000) == 120.0
    assert plot.first_time_reaching(returns, 3000) == 240.0
    assert plot.first_time_reaching(returns, 2000, x="transitions") == 2000.0
    assert plot.first_time_reaching(returns, 4000) is None


def test_threshold_table_two_seeds_mean():
    row = table_row([run([0, 2100, 3100]), run([0, 0, 2500])])
    assert row[:4] == ["FastTD3", "2", "mean 90 (60; 120)", "1/2 reached (120; not reached)"]
    assert row[4:] == ["3100 (120); 2500 (120)", "3100; 2500", "2,000; 2,000"]


def test_threshold_table_median_counts_misses_as_slowest():
    # Times to 2000: 60, not reached, 180, 120, not reached: sorted 60, 120, 180, inf, inf
    seeds = [run([0, 2000]), run([0, 100]), run([0, 0, 0, 2001]), run([0, 0, 2500]), run([0, 1999])]
    row = table_row(seeds)
    assert row[2] == "3/5 reached, median 180 (60; not reached; 180; 120; not reached)"
    assert row[3] == "0/5 reached, median not reached (not reached; not reached; not reached; not reached; not reached)"
    # With four seeds the median is the mean of the middle two; one of them a miss makes it a miss
    assert table_row(seeds[:4])[2] == "3/4 reached, median 150 (60; not reached; 180; 120)"
    assert table_row(seeds[1:])[2] == "2/4 reached, median not reached (not reached; 180; 120; not reached)"


@pytest.mark.parametrize("count", [1, 3, 4, 5, 8, 10])
def test_interquartile_mean_is_scipys_trimmed_mean(count):
    stats = pytest.importorskip("scipy.stats")
    values = np.random.default_rng(count).normal(size=count) * 1000
    assert plot.interquartile_mean(values) == pytest.approx(stats.trim_mean(values, 0.25))
    # By hand: 8 values cut 2 at each end
    assert plot.interquartile_mean([100, 1, 2, 3, 4, 5, 6, -100]) == 3.5


def test_bootstrap_interval_brackets_the_statistic_and_collapses_for_equal_seeds():
    values = np.array([-94.0, 2595.0, 2050.0, 3000.0, 1200.0])
    low, high = plot.bootstrap_interval(values)
    assert values.min() <= low <= plot.interquartile_mean(values) <= high <= values.max()
    assert plot.bootstrap_interval(np.full(4, 7.0)) == (7.0, 7.0)


def test_budget_table_reads_each_seed_at_the_budget():
    # Returns at 120 s: 2500, 100, 1800 (the third seed evaluated at 0, 60, 120, 180); a run that ended at 60 s is left out
    seeds = [run([0, 1000, 2500, 4000]), run([0, 50, 100]), run([0, 900, 1800, 2700]), run([0, 5000])]
    table = plot.budget_table("Hopper-v5", {"fasttd3": seeds}, 120.0)
    row = [cell.strip() for cell in table.splitlines()[2].strip("|").split("|")]
    assert row[0] == "FastTD3" and row[1] == "3"
    assert row[2].startswith("1467 [")  # 3 seeds: the IQM is their mean
    assert row[3:] == ["1800", "100", "2500; 100; 1800"]
    with pytest.raises(ValueError, match="no evaluation"):
        plot.return_at(run([0, 1]), -30.0)


def test_update_throughput_times_every_mode_interleaved():
    update_throughput = load_benchmark("update_throughput")
    config = update_throughput.Config("tiny", 3, 1, [8], [8], batch_size=16, num_atoms=11)
    modes = ["fp32 eager", "bf16 eager", "bf16 eager, unfused"]
    measured, peaks = update_throughput.fasttd3_samples_per_second(config, th.device("cpu"), modes, min_seconds=0.3, rounds=2)
    assert list(measured) == modes
    assert all(samples > 0 and first_call > 0 for samples, first_call in measured.values())
    assert set(peaks) == {False, True} and all(peak > 0 for peak in peaks.values())


@pytest.mark.skipif(not fused.kernel_works(th.float32), reason="this torch build has no working fused kernel")
def test_gradient_step_flops_count_the_matmuls_of_a_train_step():
    # Independent count: torch's FLOP counter over two gradient steps (two critic steps, one actor
    # step), with a formula for the fused Linear+ReLU kernel, which it does not know
    update_throughput = load_benchmark("update_throughput")
    config = update_throughput.Config("tiny", 7, 3, [16, 8], [32, 16], batch_size=64, num_atoms=11)
    # (The fused kernels compute the first layer's input gradient for the action columns only, as the count does)
    model = update_throughput.filled_model(config, th.device("cpu"), amp=False, compile=False, fuse_linear_relu=True)

    def linear_pointwise_flops(x_shape, weight_shape, *args, **kwargs) -> int:
        return 2 * x_shape[0] * x_shape[1] * weight_shape[0]

    fused_kernel = {th.ops.mkldnn._linear_pointwise: linear_pointwise_flops}
    with flop_counter.FlopCounterMode(display=False, custom_mapping=fused_kernel) as counter:
        model.train(gradient_steps=2, batch_size=config.batch_size)
    assert model.actor.optimizer.state  # the actor step ran
    assert th.ops.mkldnn._linear_pointwise in counter.get_flop_counts()["Global"]
    assert counter.get_total_flops() == 2 * config.batch_size * update_throughput.gradient_step_flops(config)


def test_soak_summary_against_hand_worked_figures():
    soak = load_benchmark("soak")
    # 10 records: RSS 100 MB during the warm-up (first 20%), then 100 + 10 MB per record; speed 200/s, then 180/s
    rows = [
        {"seconds": 60.0 * (i + 1), "rss_mb": 100.0 + 10 * max(i - 1, 0), "cuda_reserved_mb": 0.0,
         "transitions_per_s": 200.0 if i < 6 else 180.0}
        for i in range(10)
    ]  # fmt: skip
    summary = soak.summarize(rows, warmup=0.2)
    # After the warm-up (seconds >= 120): records 1-9; fifths of 9 records: one record each, 1 and 9
    assert summary["rss_mb_after_warmup"] == 100.0 and summary["rss_mb_at_end"] == 180.0
    assert summary["rss_growth_mb"] == 80.0
    assert summary["rss_growth_mb_per_hour"] == pytest.approx(80.0 / (480 / 3600))
    assert summary["speed_at_end_vs_after_warmup"] == pytest.approx(180.0 / 200.0)
