"""
The benchmark tools: ``plot.py``'s tables (per seed, and across seeds with rliable's IQM and stratified
bootstrap intervals) against values worked out by hand, and tiny runs of ``update_throughput.py``,
``learning.py`` and ``normalizer_features.py``.
"""

import csv
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from torch.utils import flop_counter

from sb3_fasttd3 import FastTD3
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


# A seed's time to a threshold, with the transitions (t) and gradient updates (u) behind it
AT60, AT120, AT180 = "60 (1,000 t / 60 u)", "120 (2,000 t / 120 u)", "180 (3,000 t / 180 u)"


def test_threshold_table_two_seeds_mean():
    row = table_row([run([0, 2100, 3100]), run([0, 0, 2500])])
    assert row[:4] == ["FastTD3", "2", f"mean 90 ({AT60}; {AT120})", f"1/2 reached ({AT120}; not reached)"]
    assert row[4:] == ["3100 (120); 2500 (120)", "3100; 2500", "2,000; 2,000", "120; 120", "unknown"]  # no metadata files


def test_threshold_table_median_counts_misses_as_slowest():
    # Times to 2000: 60, not reached, 180, 120, not reached: sorted 60, 120, 180, inf, inf
    seeds = [run([0, 2000]), run([0, 100]), run([0, 0, 0, 2001]), run([0, 0, 2500]), run([0, 1999])]
    row = table_row(seeds)
    assert row[2] == f"3/5 reached, median 180 ({AT60}; not reached; {AT180}; {AT120}; not reached)"
    assert row[3] == "0/5 reached, median not reached (not reached; not reached; not reached; not reached; not reached)"
    # With four seeds the median is the mean of the middle two; one of them a miss makes it a miss
    assert table_row(seeds[:4])[2] == f"3/4 reached, median 150 ({AT60}; not reached; {AT180}; {AT120})"
    assert table_row(seeds[1:])[2] == f"2/4 reached, median not reached (not reached; {AT180}; {AT120}; not reached)"


REPS = 400  # bootstrap resamples in these tests: each costs about half a millisecond (scipy's trim_mean)


def table_rows(table: str) -> list[list[str]]:
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in table.splitlines()[2:]]


@pytest.mark.parametrize("count", [1, 3, 4, 5, 8, 10])
def test_iqm_is_scipys_trimmed_mean(count):
    stats = pytest.importorskip("scipy.stats")
    values = np.random.default_rng(count).normal(size=count) * 1000
    assert plot.iqm_interval(values, REPS)[0] == pytest.approx(stats.trim_mean(values, 0.25), rel=1e-12)


def test_iqm_of_eight_seeds_is_the_mean_of_the_middle_four():
    # Sorted: -100, 1, 2, 3, 4, 5, 6, 100; two cut at each end leaves 2, 3, 4, 5
    assert plot.iqm_interval([100, 1, 2, 3, 4, 5, 6, -100], REPS)[0] == 3.5
    # Five seeds: one cut at each end (a quarter of 5 rounds down to 1)
    assert plot.iqm_interval([10, -50, 20, 30, 1000], REPS)[0] == 20.0


def test_interval_is_the_stratified_percentile_bootstrap_over_seeds():
    # Re-done by hand: resample the seeds with replacement (numpy's global generator, seeded, is what rliable
    # draws from), take each resample's IQM, and the 2.5th and 97.5th percentiles of those
    values = np.array([-94.0, 2595.0, 2050.0, 3000.0, 1200.0, 4100.0, 150.0])
    iqm, low, high = plot.iqm_interval(values, reps=REPS, seed=3)
    rng = np.random.RandomState(3)
    iqms = []
    for _ in range(REPS):
        resample = values[rng.choice(len(values), len(values), replace=True)]
        cut = len(values) // 4
        iqms.append(np.sort(resample)[cut : len(values) - cut].mean())
    assert (low, high) == pytest.approx(tuple(np.percentile(iqms, [2.5, 97.5])), rel=1e-12)
    assert values.min() < low < iqm < high < values.max()


def test_interval_is_reproducible_and_leaves_the_global_generator_alone():
    values = np.random.default_rng(0).normal(size=6) * 100
    np.random.seed(123)
    state = np.random.get_state()
    first = plot.iqm_interval(values, REPS)
    after = np.random.get_state()
    assert np.array_equal(after[1], state[1]) and after[2] == state[2]  # restored, as if never drawn from
    np.random.rand(5)  # the caller's draws do not move the next interval
    assert plot.iqm_interval(values, REPS) == first
    assert plot.iqm_interval(values, REPS, seed=1) != first  # another resampling seed, other bounds


def test_interval_collapses_when_all_seeds_are_equal():
    assert plot.iqm_interval(np.full(5, 7.0), REPS) == (7.0, 7.0, 7.0)
    # 0.1 * 3 / 3 rounds above 0.1: still a finite interval of width (about) zero
    assert plot.iqm_interval([0.1, 0.1, 0.1], REPS) == pytest.approx((0.1, 0.1, 0.1), rel=1e-12)
    assert plot.iqm_interval([0.1, 0.1, 0.1, 0.1, np.inf], REPS)[0] == pytest.approx(0.1, rel=1e-12)
    assert plot.iqm_interval([-3.5], REPS) == (-3.5, -3.5, -3.5)
    with pytest.raises(ValueError, match="one value per seed"):
        plot.iqm_interval([], REPS)
    with pytest.raises(ValueError, match="numbers or \\+inf"):
        plot.iqm_interval([1.0, np.nan], REPS)


def test_interval_with_unreached_seeds():
    # One of four unreached: cut from the top, the IQM is the mean of 120 and 180; resamples that draw it twice
    # or more (26% of them) are infinite, so the upper bound is
    iqm, low, high = plot.iqm_interval([60, 180, np.inf, 120], REPS)
    assert iqm == 150.0 and 60 <= low < 150 and high == np.inf
    # Two of four: the middle holds one, the IQM is infinite (not nan)
    assert plot.iqm_interval([60, np.inf, 120, np.inf], REPS)[0] == np.inf
    assert plot.iqm_interval([np.inf, np.inf, np.inf], REPS) == (np.inf, np.inf, np.inf)


def test_time_to_threshold_per_seed_with_a_censored_seed():
    assert plot.time_to_threshold(run([0, 1500, 2500, 1800, 3200]), 2000) == 120.0
    assert plot.time_to_threshold(run([0, 1500, 2000]), 2000) == 120.0  # reaching is >=
    assert plot.time_to_threshold(run([0, 1999, 1500]), 2000) == np.inf


def test_time_table_reports_more_than_a_quarter_unreached_as_not_reached():
    # Times to 2000: 60, 180 (a run that trained 300 s), 120, and a seed that trained 240 s without reaching it:
    # "> 240", the censoring time of the unreached seed
    reached = [run([0, 2000]), run([0, 0, 0, 2100, 2200, 2300]), run([0, 0, 2500])]
    unreached = run([0, 100, 200, 300, 400])
    rows = table_rows(plot.time_table("Hopper-v5", {"fasttd3": [*reached, unreached]}, [2000, 3000], REPS))
    label, threshold, count, interval, median, worst, transitions, updates = rows[0]
    assert [label, threshold, count, median, worst] == ["FastTD3", "2000", "3/4", "150", "> 240"]
    # 1 of 4 unreached (not more than a quarter): the IQM is the mean of the middle two, 120 and 180
    assert interval.startswith("150 [") and interval.endswith(", > 240]")
    # The same in work: 1000 transitions (and 60 updates) a minute, the unreached seed stopped at 4000 (240)
    assert transitions == "2,500 (worst > 4,000)" and updates == "150 (worst > 240)"
    assert rows[1][1:6] == ["3000", "0/4", "> 300 [> 300, > 300]", "> 300", "> 300"]  # all four unreached
    assert rows[1][6:] == ["> 5,000 (worst > 5,000)", "> 300 (worst > 300)"]
    # 1 of 3 unreached (a third): the IQM is the mean of all three, so not reached; the median is 180
    rows = table_rows(plot.time_table("Hopper-v5", {"fasttd3": [reached[0], reached[1], unreached]}, [2000], REPS))
    assert rows[0][2] == "2/3" and rows[0][4:6] == ["180", "> 240"]
    # Resamples without the unreached seed (30%) have IQMs of 60, 100, 140 or 180: a finite lower bound
    iqm, low = rows[0][3].split(" [")[0], rows[0][3].split(" [")[1].split(",")[0]
    assert iqm == "> 240" and 60 <= float(low) <= 100 and rows[0][3].endswith(", > 240]")
    # 1 of 5: cut from the top, the IQM is the mean of 60, 120, 180 (sorted 60, 60, 120, 180, inf)
    rows = table_rows(plot.time_table("Hopper-v5", {"fasttd3": [*reached, reached[0], unreached]}, [2000], REPS))
    assert rows[0][2] == "4/5" and rows[0][3].startswith("120 [")


def test_returns_table_per_unit_of_work():
    # 1000 transitions a minute; an evaluation due at a multiple lands up to 1% of it late (the vector step it ends)
    late = run([0, 1000, 2000])
    late["transitions"] = np.array([0.0, 1008.0, 2016.0])
    seeds = [late, run([0, 500])]
    table = plot.returns_table("Hopper-v5", {"fasttd3": seeds}, [1000, 2000], REPS, x="transitions")
    assert "return at 1,000 transitions: IQM [95% CI]" in table.splitlines()[0]
    cells = table_rows(table)[0]
    # At 1000: both seeds (1000 and 500); at 2000: the first only, the second ended at 1,000 transitions
    assert cells[2].startswith("750 [") and cells[3:5] == ["750", "500"]
    assert cells[5].startswith("2000 [2000, 2000] (1 of 2 seeds: 1 ended before 2,000 transitions)")
    assert cells[-2] == "1000 (1000)"  # the mean of 0, 1000 and 2000: the seed that trained 2000 transitions only
    assert cells[-1] == "2000; ended at 1,000 transitions"


def test_return_at_is_the_last_evaluation_at_or_before():
    seeds = [run([0, 1000, 2500, 4000]), run([0, 50, 100]), run([0, 900, 1800, 2700]), run([0, 5000])]
    assert plot.return_at(seeds[0], 150.0) == 2500.0  # evaluations at 0, 60, 120 by then: the one at 120
    assert plot.return_at(seeds[0], 118.0) == 1000.0  # the one at 60
    late = {**seeds[0], "wall_clock_s": np.array([0.0, 60.4, 120.6, 180.2])}
    assert plot.return_at(late, 120.0) == 2500.0  # landed 0.6 s late: still the evaluation due at 120 s
    assert plot.return_at(late, 60.0) == 1000.0
    # The run that trained only 60 s is left out at 120 s, not read at its last evaluation
    assert plot.returns_at(seeds, 120.0).tolist() == [2500.0, 100.0, 1800.0]
    assert plot.returns_at(seeds, 60.0).tolist() == [1000.0, 50.0, 900.0, 5000.0]
    with pytest.raises(ValueError, match="no evaluation"):
        plot.return_at(run([0, 1]), -30.0)


def test_last_evaluations_mean_is_over_the_last_five_by_the_point():
    # Reached 3000, then fell back: the return at the point hides the fall, the mean of the last five does not
    fell = run([0, 1000, 3000, 3000, 200, 3000, 3000, 9999])
    assert plot.return_at(fell, 360.0) == 3000.0
    assert plot.last_evaluations_mean(fell, 360.0) == pytest.approx((3000 + 3000 + 200 + 3000 + 3000) / 5)
    assert plot.last_evaluations_mean(fell, 120.0) == pytest.approx((0 + 1000 + 3000) / 3)  # fewer than five yet
    stayed = run([0, 3000, 3000, 3000, 3000, 3000, 3000])
    rows = table_rows(plot.returns_table("Hopper-v5", {"fasttd3": [fell, stayed]}, [360], REPS))
    assert rows[0][-2] == "2440 (2720)"  # worst seed 2440, median of 2440 and 3000


def test_returns_table_across_points():
    seeds = [run([0, 1000, 2500, 4000]), run([0, 50, 100]), run([0, 900, 1800, 2700]), run([0, 5000])]
    rows = table_rows(plot.returns_table("Hopper-v5", {"fasttd3": seeds}, [60, 120, 240], REPS))
    row = rows[0]
    assert row[:2] == ["FastTD3", "4"]
    # At 60 s: 1000, 50, 900, 5000; IQM of 4 = mean of the middle two (900, 1000)
    assert row[2].startswith("950 [") and row[3:5] == ["950", "50.00"]
    # At 120 s: the 60 s run left out, and said so; 3 seeds: the IQM is their mean
    assert row[5].startswith("1467 [") and row[5].endswith("] (3 of 4 seeds: 1 ended before 120 s)")
    assert row[6:8] == ["1800", "100"]
    # At 240 s no run trained that long
    assert row[8:11] == ["no run trained 240 s", "", ""]
    assert row[11] == ""  # no run trained 240 s: no last evaluations to average
    assert row[12] == "ended at 180 s; ended at 120 s; ended at 180 s; ended at 60 s"


def write_run(folder: Path, lane: str, seed: int, returns: list[float]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["wall_clock_s,transitions,gradient_steps,eval_return_mean,eval_return_std"]
    lines += [f"{60.0 * i + 0.1},{1000 * i},{10 * i},{value},1.0" for i, value in enumerate(returns)]
    (folder / f"{lane}_seed{seed}.csv").write_text("\n".join(lines) + "\n")


def test_plot_script_writes_the_markdown_and_the_profile(tmp_path, monkeypatch):
    matplotlib_image = pytest.importorskip("matplotlib.image")
    task = tmp_path / "Hopper-v5"
    # fasttd3: 5 seeds, returns at 120 s 100, 200, 300, 400, 5000 (seed 4 also reaches 3000); td3: 2 seeds
    for seed, value in enumerate([100, 200, 300, 400, 5000]):
        write_run(task, "fasttd3", seed, [0, value / 2, value])
    write_run(task, "fasttd3", 10, [0, 0, 2500])  # left out by --seeds
    write_run(task, "td3", 0, [0, 1000, 2000])
    write_run(task, "td3", 1, [0, 1000])  # trained 60 s only
    # The processors, from the runs' metadata: one recorded with the bf16 flag, the others before it existed
    (task / "td3_seed0.json").write_text(json.dumps({"machine": {"cpu": "Test CPU", "bf16_units": True}}))
    (task / "td3_seed1.json").write_text(json.dumps({"machine": {"cpu": "AMD EPYC"}}))
    markdown = tmp_path / "report.md"
    arguments = ["--results", str(tmp_path), "--at", "60", "120", "--threshold", "2000", "--seeds", "0", "1", "2", "3", "4"]
    arguments += ["--name", "check", "--reps", str(REPS), "--markdown", str(markdown)]
    monkeypatch.setattr(sys, "argv", ["plot.py", *arguments])
    plot.main()
    text = markdown.read_text()
    assert text.startswith("## Hopper-v5\n")
    returns = {row[0]: row for row in table_rows(text.split("\n\n")[3])}
    assert set(returns) == {"FastTD3", "SB3 TD3"}
    fasttd3 = returns["FastTD3"]
    # At 120 s: 100, 200, 300, 400, 5000: one cut at each end, IQM 300; the worst seed 100
    assert fasttd3[1] == "5 (0, 1, 2, 3, 4)" and fasttd3[5].startswith("300 [") and fasttd3[6:8] == ["300", "100"]
    assert returns["SB3 TD3"][5].endswith("(1 of 2 seeds: 1 ended before 120 s)")
    times = table_rows(text.split("\n\n")[2])
    # Seed 4 reaches 2000 at 60 s; the four others stop at 120 s (2000 transitions, 20 updates) without it
    work = ["> 2,000 (worst > 2,000)", "> 20 (worst > 20)"]
    assert times[0] == ["FastTD3", "2000", "1/5", "> 120 [> 120, > 120]", "> 120", "> 120", *work]
    assert times[1][:3] == ["SB3 TD3", "2000", "1/2"]
    per_seed = {row[0]: row for row in table_rows(text.split("\n\n")[1])}
    assert per_seed["SB3 TD3"][-1] == "Test CPU (bf16 units); AMD EPYC, AVX2 (no bf16 units)"
    assert per_seed["FastTD3"][-1] == "unknown"
    image = matplotlib_image.imread(task / "Hopper-v5_check_profile.png")
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert (task / "Hopper-v5_check_wallclock.png").exists()


def test_learning_benchmark_writes_its_csv_logs_and_model(tmp_path):
    # A short run of benchmarks/learning.py as the benchmark scripts call it, with --log-dir and --save-model
    out, logs, saved = tmp_path / "run.csv", tmp_path / "logs", tmp_path / "model.zip"
    command = [sys.executable, str(BENCHMARKS / "learning.py"), "--algo", "fasttd3", "--env", "Pendulum-v1", "--seed", "3"]
    command += ["--timesteps", "1600", "--eval-every", "0.5", "--eval-episodes", "2", "--set", "batch_size=64"]
    command += ["--out", str(out), "--log-dir", str(logs), "--save-model", str(saved)]
    subprocess.run(command, check=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    with out.open() as file:
        rows = list(csv.DictReader(file))
    assert list(rows[0]) == ["wall_clock_s", "transitions", "gradient_steps", "eval_return_mean", "eval_return_std"]
    assert rows[0]["transitions"] == "16" and rows[-1]["transitions"] == "1600" and len(rows) >= 2
    metadata = json.loads(out.with_suffix(".json").read_text())
    assert (
        metadata["seed"] == 3
        and metadata["hyperparams"]["batch_size"] == "64"
        and metadata["commit"] == load_benchmark("common").code_version()
        and metadata["final"] == {key: float(value) if "." in value else int(value) for key, value in rows[-1].items()}
    )
    with (logs / "progress.csv").open() as file:
        progress = list(csv.DictReader(file))
    # One row per evaluation, with the train/ diagnostics (no episode ended: Pendulum's last 200 steps, these 100)
    assert len(progress) == len(rows) and "train/obs_mean_abs_max" in progress[0]
    assert any(row["train/critic_loss"] for row in progress)
    model = FastTD3.load(saved)
    assert model.num_timesteps == 1600 and model.batch_size == 64
    # normalizer_features.py lists the saved normaliser's features by |running mean|
    command = [sys.executable, str(BENCHMARKS / "normalizer_features.py"), "--model", str(saved), "--env", "Pendulum-v1"]
    listing = subprocess.run([*command, "--top", "2", "--episodes", "2"], check=True, capture_output=True, text=True)
    rows = [
        line.strip("|").split("|") for line in listing.stdout.splitlines() if line.startswith("| ") and "feature" not in line
    ]
    running_mean = next(iter(model.policy.obs_normalizer.normalizers.values())).mean
    assert [int(row[0]) for row in rows] == running_mean.abs().argsort(descending=True)[:2].tolist()
    assert float(rows[0][1]) == pytest.approx(running_mean[int(rows[0][0])].item(), abs=1e-3)
    assert "400 evaluation steps over 2 episodes" in listing.stdout  # Pendulum's episodes last 200 steps


def test_code_version_names_the_commit_and_code_changes_but_not_results(tmp_path):
    common = load_benchmark("common")
    assert common.code_version(tmp_path) is None  # not a checkout
    (tmp_path / "sb3_fasttd3").mkdir()
    (tmp_path / "sb3_fasttd3" / "algo.py").write_text("x = 1\n")
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / "benchmarks" / "results" / "run.csv").write_text("a\n")
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "c"], check=True)
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], check=True, capture_output=True, text=True)
    assert common.code_version(tmp_path) == head.stdout.strip()
    (tmp_path / "benchmarks" / "results" / "run.csv").write_text("a\n1\n")  # a lane writing its results
    assert common.code_version(tmp_path) == head.stdout.strip()
    (tmp_path / "sb3_fasttd3" / "algo.py").write_text("x = 2\n")
    assert common.code_version(tmp_path) == head.stdout.strip() + "+changes"


def test_learning_benchmark_evaluates_every_n_transitions(tmp_path):
    # Pendulum's entry has 16 envs: a vector step adds 16 transitions, so the evaluations land at the first step,
    # then at the first step at or past each multiple of 500, and at the end
    out = tmp_path / "run.csv"
    command = [sys.executable, str(BENCHMARKS / "learning.py"), "--algo", "fasttd3", "--env", "Pendulum-v1", "--seed", "0"]
    command += ["--timesteps", "1600", "--eval-every-transitions", "500", "--eval-episodes", "1", "--set", "batch_size=64"]
    command += ["--eval-averaged-actor", "0.01"]
    subprocess.run([*command, "--out", str(out)], check=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    with out.open() as file:
        assert [int(row["transitions"]) for row in csv.DictReader(file)] == [16, 512, 1008, 1504, 1600]
    # The averaged actor is evaluated at the same points, into its own lane's files
    with (tmp_path / "run-avg001.csv").open() as file:
        assert [int(row["transitions"]) for row in csv.DictReader(file)] == [16, 512, 1008, 1504, 1600]
    assert "rate 0.01" in json.loads((tmp_path / "run-avg001.json").read_text())["evaluated"]


def test_the_averaged_actor_is_a_polyak_average_swapped_in_and_out_exactly():
    learning = load_benchmark("learning")
    assert learning.AveragedActor.csv_path_of(Path("r/fasttd3-screen-tau002_seed1.csv"), 0.01) == Path(
        "r/fasttd3-screen-tau002-avg001_seed1.csv"
    )
    assert learning.AveragedActor.csv_path_of(Path("fasttd3_seed0.csv"), 0.05).name == "fasttd3-avg005_seed0.csv"
    model = FastTD3("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0), seed=0)
    actor = model.actor
    averaged = learning.AveragedActor(actor, 0.25, Path("unused.csv"))
    start = [p.detach().clone() for p in actor.parameters()]
    assert len(averaged.parameters) == len(start) > 0
    with th.no_grad():
        for p in actor.parameters():
            p.add_(th.randn_like(p))
    moved = [p.detach().clone() for p in actor.parameters()]
    averaged.update()
    expected = [a + 0.25 * (b - a) for a, b in zip(start, moved)]
    for average, want in zip(averaged.average, expected):
        th.testing.assert_close(average, want)
    average = [a.clone() for a in averaged.average]
    observation = th.randn(5, 3)
    with th.no_grad():
        actor_actions = actor(observation)
        averaged.swap()  # the average acts
        assert all(th.equal(p, a) for p, a in zip(actor.parameters(), average))
        assert not th.allclose(actor(observation), actor_actions)
        averaged.swap()
    # As they were, bit for bit: the actor's weights and the average's
    assert all(th.equal(p, m) for p, m in zip(actor.parameters(), moved))
    assert all(th.equal(a, b) for a, b in zip(averaged.average, average))


def test_learning_benchmark_scales_the_training_rewards_only():
    # --reward-scale: the same actions on the same seeds give the rewards times the scale, observations unchanged
    learning = load_benchmark("learning")
    plain, scaled = (make_vec_env("Pendulum-v1", n_envs=2, seed=5) for _ in range(2))
    scaled = learning.ScaledRewards(scaled, 0.01)
    np.testing.assert_array_equal(plain.reset(), scaled.reset())
    actions = np.random.default_rng(0).uniform(-2, 2, size=(50, 2, 1)).astype(np.float32)
    for action in actions:
        observations, rewards, dones, _ = plain.step(action)
        scaled_observations, scaled_rewards, scaled_dones, _ = scaled.step(action)
        np.testing.assert_array_equal(observations, scaled_observations)
        np.testing.assert_array_equal(dones, scaled_dones)
        np.testing.assert_array_equal(scaled_rewards, rewards * 0.01)
        assert rewards.min() < -0.1  # Pendulum's rewards are not all near 0, so the scaling shows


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


def test_pairs_table_compares_each_pair_within_itself(tmp_path, monkeypatch, capsys):
    table = load_benchmark("pairs_table")

    def write(task: str, lane: str, seed: int, rows: list[tuple[float, float]]) -> None:
        (tmp_path / task).mkdir(exist_ok=True)
        lines = ["wall_clock_s,transitions,gradient_steps,eval_return_mean,eval_return_std"]
        lines += [f"{seconds},{100 * seconds},{10 * seconds},{value},1.0" for seconds, value in rows]
        (tmp_path / task / f"{lane}_seed{seed}.csv").write_text("\n".join(lines) + "\n")
        (tmp_path / task / f"{lane}_seed{seed}.json").write_text(json.dumps({"machine": {"cpu": "Test CPU"}}))

    # Hopper, TD3 seed 0: 3000 against 1500 at 1200 s (2x, met), the means of the evaluations up to 1200 s 2000 and
    # 1500 (1.33x); seed 1: 2000 against 1600 (1.25x, not met), the means of the last five 1200 (the first of six,
    # 9000, left out) and 1600 (0.75x)
    write("Hopper-v5", "fasttd3-vs-td3", 0, [(600.0, 1000.0), (1200.0, 3000.0), (1300.0, 9999.0)])
    write("Hopper-v5", "td3-vs-fasttd3", 0, [(1200.5, 1500.0)])
    early = [(100.0, 9000.0), *((seconds, 1000.0) for seconds in (200.0, 400.0, 600.0, 800.0))]
    write("Hopper-v5", "fasttd3-vs-td3", 1, [*early, (1200.0, 2000.0)])
    write("Hopper-v5", "td3-vs-fasttd3", 1, [(1200.0, 1600.0)])
    # Walker2d, SAC seed 0: the peer below 0 has no ratio; FastTD3 above 0 meets the target
    write("Walker2d-v5", "fasttd3-vs-sac", 0, [(1200.0, 300.0)])
    write("Walker2d-v5", "sac-vs-fasttd3", 0, [(1200.0, -5.0)])
    machine = {"cpu": "AMD EPYC", "bf16_units": True, "cpu_capability": "AVX512"}
    (tmp_path / "Walker2d-v5" / "fasttd3-vs-sac_seed0.json").write_text(json.dumps({"machine": machine}))
    # HalfCheetah, TD3 seed 0: the peer stopped at 900 s, so the pair is not compared
    write("HalfCheetah-v5", "fasttd3-vs-td3", 0, [(1200.0, 5000.0)])
    write("HalfCheetah-v5", "td3-vs-fasttd3", 0, [(900.0, 1000.0)])
    monkeypatch.setattr(sys, "argv", ["pairs_table.py", "--results", str(tmp_path)])
    table.main()
    printed = capsys.readouterr().out
    assert "| Hopper-v5 | SB3 TD3 | 0 | 3000 | 120000 | 12000 | 1500 | 120050 | 12005 | 2.00 | yes | 1.33 |" in printed
    assert "| Hopper-v5 | SB3 TD3 | 1 | 2000 | 120000 | 12000 | 1600 | 120000 | 12000 | 1.25 | no | 0.75 |" in printed
    assert "| Walker2d-v5 | SB3 SAC | 0 | 300 |" in printed and "| -5 | 120000 | 12000 | n/a | yes | n/a |" in printed
    assert "| HalfCheetah-v5 | SB3 TD3 | 0 | not run to 1200 s |" in printed
    # Each pair names its processor: model, vector instructions where recorded, bf16 units or not
    assert "| 1.25 | no | 0.75 | Test CPU |" in printed and "| n/a | yes | n/a | AMD EPYC, AVX512 (bf16 units) |" in printed
    assert "reaches 1.5x its peer in 2 of 3 pairs; processors: Test CPU; AMD EPYC, AVX512 (bf16 units)" in printed


def test_soak_summary_against_hand_worked_figures():
    soak = load_benchmark("soak")
    # 12 records a minute apart: the buffer full from record 3 (180 s) on; RSS 100 MB, then 10 MB more per record from
    # record 4 on (600 MB/h); malloc in use flat at 50 MB; speed 200/s, then 180/s from record 8 on
    rows = [
        {"seconds": 60.0 * i, "buffer_full": int(i >= 3), "rss_mb": 100.0 + 10 * max(i - 3, 0), "rss_anon_mb": 80.0,
         "malloc_in_use_mb": 50.0, "cuda_reserved_mb": 0.0, "transitions_per_s": 200.0 if i < 8 else 180.0}
        for i in range(12)
    ]  # fmt: skip
    summary = soak.summarize(rows, warmup=0.2)
    # Judged from the fill (180 s, later than 20% of 660 s): records 3-11, one record per fifth of 9
    assert summary["buffer_filled_at_s"] == 180.0 and summary["judged_from_s"] == 180.0
    assert summary["records_judged"] == 9
    assert summary["rss_mb_first_fifth"] == 100.0 and summary["rss_mb_last_fifth"] == 180.0
    # Least squares over records 3-11 (RSS 100, 110, ..., 180, exactly linear from record 3 on): 10 MB a minute
    assert summary["rss_slope_mb_per_hour"] == pytest.approx(600.0)
    assert summary["malloc_in_use_slope_mb_per_hour"] == pytest.approx(0.0, abs=1e-9)
    assert summary["rss_anon_slope_mb_per_hour"] == pytest.approx(0.0, abs=1e-9)
    assert summary["speed_last_vs_first_fifth"] == pytest.approx(180.0 / 200.0)
    # A buffer that never fills leaves nothing to judge, and says so
    unfilled = soak.summarize([{**row, "buffer_full": 0} for row in rows], warmup=0.2)
    assert unfilled["records_judged"] == 0 and "fill" in unfilled["verdict"]


def test_defaults_table_compares_the_pairs_at_the_budget_and_counts_ties_as_not_beaten(tmp_path, monkeypatch, capsys):
    table = load_benchmark("defaults_table")
    monkeypatch.setattr(table, "RESULTS", tmp_path)

    def write(task: str, lane: str, rows: list[tuple[float, float]], seed: int = 0) -> None:
        (tmp_path / task).mkdir(exist_ok=True)
        lines = ["wall_clock_s,transitions,gradient_steps,eval_return_mean,eval_return_std"]
        lines += [f"{seconds},{100 * seconds},{10 * seconds},{value},1.0" for seconds, value in rows]
        (tmp_path / task / f"{lane}_seed{seed}.csv").write_text("\n".join(lines) + "\n")
        (tmp_path / task / f"{lane}_seed{seed}.json").write_text(json.dumps({"machine": {"cpu": "Test CPU"}}))

    write("HalfCheetah-v5", "fasttd3-defaults", [(0.0, -1.0), (590.0, 3000.0), (660.0, 9999.0)])  # 660 s: past the budget
    write("HalfCheetah-v5", "td3-paired", [(0.0, -1.0), (600.5, 1500.0)])
    write("InvertedPendulum-v5", "fasttd3-defaults", [(600.0, 1000.0)])
    write("InvertedPendulum-v5", "td3-paired", [(600.0, 1000.0)])
    write("Hopper-v5", "fasttd3-defaults", [(600.0, 900.0)])
    write("Hopper-v5", "td3-paired", [(600.0, 1800.0)])
    # The shipped entries: HalfCheetah's at 3500 (3000 is 85.7% of it), Hopper's at 1200 (900 is 75.0%)
    write("HalfCheetah-v5", "fasttd3-shipped", [(300.0, 2000.0), (600.0, 3500.0)])
    write("Hopper-v5", "fasttd3-shipped", [(600.0, 1200.0)])
    # Negative returns near 0: two decimals, no ratio, and the higher return still beats
    write("Reacher-v5", "fasttd3-defaults", [(600.0, -4.513)])
    write("Reacher-v5", "td3-paired", [(600.0, -5.2)])
    monkeypatch.setattr(sys, "argv", ["defaults_table.py", "--at", "600"])
    table.main()
    printed = capsys.readouterr().out
    assert "| HalfCheetah-v5 | 3000 | 59000 | 5900 | 1500 | 60050 | 6005 | 2.00 | beats | 3500 | 85.7% |" in printed
    assert "| InvertedPendulum-v5 | 1000 |" in printed and "tie (both solve) | |" in printed
    assert "| Hopper-v5 | 900 |" in printed and "0.50 | loses | 1200 | 75.0% |" in printed
    assert "| Reacher-v5 | -4.51 | 60000 | 6000 | -5.20 | 60000 | 6000 | n/a | beats | |" in printed
    assert "| Walker2d-v5 | not run |" in printed
    assert "beats SB3 TD3 on 2 of 4 tasks run; processors: Test CPU" in printed
    assert "80% of its shipped entry's return on 1 of the 2 tasks whose entry has run" in printed

    # Another seed's pairs, and only theirs
    write("Hopper-v5", "fasttd3-defaults", [(600.0, 700.0)], seed=1)
    write("Hopper-v5", "td3-paired", [(600.0, 350.0)], seed=1)
    monkeypatch.setattr(sys, "argv", ["defaults_table.py", "--seed", "1"])
    table.main()
    printed = capsys.readouterr().out
    assert "| Hopper-v5 | 700 | 60000 | 6000 | 350 | 60000 | 6000 | 2.00 | beats | |" in printed
    assert "| HalfCheetah-v5 | not run |" in printed and "beats SB3 TD3 on 1 of 1 tasks run" in printed

    # A candidate's lane: per task, the first of the listed lanes with a run (Hopper's own TD3 pair, HalfCheetah's
    # earlier one; HalfCheetah's rerun entry, Hopper's earlier one)
    write("Hopper-v5", "fasttd3-candidate", [(600.0, 1500.0)])
    write("Hopper-v5", "td3-paired-candidate", [(600.0, 500.0)])
    write("HalfCheetah-v5", "fasttd3-candidate", [(600.0, 4000.0)])
    write("HalfCheetah-v5", "fasttd3-shipped-rerun", [(600.0, 5000.0)])
    lanes = ["--ours", "fasttd3-candidate", "--theirs", "td3-paired-candidate", "td3-paired"]
    monkeypatch.setattr(sys, "argv", ["defaults_table.py", *lanes, "--entry", "fasttd3-shipped-rerun", "fasttd3-shipped"])
    table.main()
    printed = capsys.readouterr().out
    assert "| task | FastTD3 fasttd3-candidate at 600 s |" in printed and "| fasttd3-candidate / entry |" in printed
    assert "| Hopper-v5 | 1500 | 60000 | 6000 | 500 | 60000 | 6000 | 3.00 | beats | 1200 | 125.0% |" in printed
    assert "| HalfCheetah-v5 | 4000 | 60000 | 6000 | 1500 | 60050 | 6005 | 2.67 | beats | 5000 | 80.0% |" in printed
    assert "| Reacher-v5 | not run |" in printed and "FastTD3 (fasttd3-candidate) beats SB3 TD3 on 2 of 2 tasks" in printed
    assert "80% of its shipped entry's return on 2 of the 2 tasks" in printed

    # The defaults with an earlier version's runs where the current one has none: those rows name their lane
    write("InvertedPendulum-v5", "fasttd3-defaults-earlier", [(600.0, 1000.0)])
    monkeypatch.setattr(sys, "argv", ["defaults_table.py", "--ours", "fasttd3-defaults-current", "fasttd3-defaults-earlier"])
    table.main()
    printed = capsys.readouterr().out
    assert "| InvertedPendulum-v5 (fasttd3-defaults-earlier) | 1000 |" in printed and "| Hopper-v5 | not run |" in printed
