"""Learning benchmark: one algorithm, one task, one seed, a fixed wall-clock (or timestep) budget.

Trains with the algorithm's tuned zoo-format hyperparameters (FastTD3 and FastSAC: the package's
``hyperparams/fasttd3.yml`` / ``fastsac.yml``; SB3 TD3/SAC and sb3-contrib TQC and CrossQ: the installed
rl_zoo3's own files, not retyped), evaluates deterministically on separate envs every ``--eval-every`` seconds
of *training* wall-clock (evaluation time is excluded from the clock) or, with
``--eval-every-transitions``, every that many transitions (the first evaluation at or after each
multiple: tables per unit of work that do not depend on the processor), and writes a CSV of
``wall_clock_s, transitions, gradient_steps, eval_return_mean, eval_return_std`` with a JSON
file of metadata (command, hyperparameters, machine, threads, commit) next to it.

``--eval-averaged-actor RATE...`` (FastTD3, FastSAC) also keeps, for each rate, a Polyak average of the actor's
weights, ``average <- average + rate * (actor - average)`` after every vector step, and evaluates it right after
the actor at every evaluation, on the same eval envs (the training run is the same: evaluation draws no training
randomness), into ``<lane>-avg<rate digits>_seed<N>.csv`` beside ``--out`` (rate 0.01: ``-avg001``): whether a
slower-moving copy of the deterministic policy keeps what the actor's snapshots lose between evaluations (on
Walker2d's falls it does not: benchmarks/README.md, "Hopper and Walker2d past the plateau").

Example::

    python benchmarks/learning.py --algo fasttd3 --env HalfCheetah-v5 --seed 0 --budget-seconds 1800

Under ``torchrun`` (FastTD3/FastSAC data-parallel, one model over the ranks), rank 0 evaluates, decides
when the budget is spent (its decision is broadcast at every step, so that the ranks stop together)
and writes the files; ``transitions`` counts those of all ranks.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import torch as th
import torch.distributed as dist
import yaml
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper

sys.path.insert(0, str(Path(__file__).parent))
from common import code_version, load_hyperparams, machine_info, make_env, to_constructor_kwargs, write_csv

from sb3_fasttd3.common.distributed import is_main_process, launched_ranks
from sb3_fasttd3.presets import CPU, CPU_N_ENVS
from sb3_fasttd3.zoo import algorithm_classes

ALGOS = {**algorithm_classes(), "td3": TD3, "sac": SAC, "tqc": TQC, "crossq": CrossQ}
COLUMNS = ["wall_clock_s", "transitions", "gradient_steps", "eval_return_mean", "eval_return_std"]


class WallClockEvaluation(BaseCallback):
    """
    Evaluate every ``every`` seconds of training time, or every ``every_transitions`` transitions where given,
    and stop after ``budget`` seconds.
    """

    def __init__(
        self,
        eval_env: VecEnv,
        budget: float,
        every: float,
        n_episodes: int,
        csv_path: Path,
        dump_logs: bool = False,
        every_transitions: int | None = None,
        averaged_actor_rates: tuple[float, ...] = (),
    ):
        super().__init__()
        self.averaged_actor_rates = averaged_actor_rates
        self.averaged_actors: list[AveragedActor] = []
        self.eval_env, self.budget, self.every, self.n_episodes = eval_env, budget, every, n_episodes
        self.every_transitions = every_transitions
        self.csv_path = csv_path
        self.dump_logs = dump_logs
        self.rows: list[dict] = []
        self.eval_seconds = 0.0

    def training_seconds(self) -> float:
        return time.perf_counter() - self.start - self.eval_seconds

    def _evaluate_policy(self) -> dict:
        """:return: The CSV row of one deterministic evaluation of the model's policy now (off the clock)."""
        started = time.perf_counter()
        mean, std = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_episodes, deterministic=True)
        self.eval_seconds += time.perf_counter() - started
        return {
            "wall_clock_s": round(self.training_seconds(), 2),
            "transitions": self.model.num_timesteps * launched_ranks(),
            "gradient_steps": self.model._n_updates,
            "eval_return_mean": round(float(mean), 2),
            "eval_return_std": round(float(std), 2),
        }

    def _evaluate(self) -> None:
        row = self._evaluate_policy()
        self.rows.append(row)
        print(json.dumps(row), flush=True)
        for averaged in self.averaged_actors:
            averaged.swap()
            averaged.rows.append(self._evaluate_policy())
            averaged.swap()
            write_csv(averaged.csv_path, COLUMNS, averaged.rows)
        if self.dump_logs:
            # The training statistics (train/...) since the last evaluation, on the same clock
            self.model.logger.record("time/training_seconds", row["wall_clock_s"])
            self.model.dump_logs()
        write_csv(self.csv_path, COLUMNS, self.rows)

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()
        self.next_evaluation = 0.0
        self.averaged_actors = [
            AveragedActor(self.model.actor, rate, AveragedActor.csv_path_of(self.csv_path, rate))
            for rate in self.averaged_actor_rates
        ]

    def _transitions(self) -> int:
        return self.model.num_timesteps * launched_ranks()

    def _on_step(self) -> bool:
        for averaged in self.averaged_actors:
            averaged.update()
        elapsed = self.training_seconds()
        due = self._transitions() if self.every_transitions else elapsed
        evaluate, go_on = due >= self.next_evaluation, elapsed < self.budget
        if launched_ranks() > 1:
            # Rank 0's clock decides for every rank (each rank must make the same number of steps)
            decision = th.tensor([evaluate, go_on])
            dist.broadcast(decision, src=0)
            evaluate, go_on = bool(decision[0]), bool(decision[1])
        if evaluate:
            if is_main_process():
                self._evaluate()
            if self.every_transitions:
                # A vector step adds n_envs transitions: the next multiple after the ones this step passed
                self.next_evaluation = (self._transitions() // self.every_transitions + 1) * self.every_transitions
            else:
                self.next_evaluation += self.every
        return go_on

    def _on_training_end(self) -> None:
        if is_main_process():
            self._evaluate()


class AveragedActor:
    """
    A Polyak average of a FastTD3/FastSAC actor's weights, evaluated in the actor's place: its weights are swapped
    into the actor for the evaluation and the actor's own put back exactly. The observation normaliser (a buffer
    of the policy, not a weight) is the current one.

    :param actor: The actor whose weights are averaged
    :param rate: The average's step towards the actor's weights at every vector step (1 / rate: its horizon in
        vector steps)
    :param csv_path: Where its evaluations are written
    """

    def __init__(self, actor: th.nn.Module, rate: float, csv_path: Path):
        self.parameters = list(actor.parameters())
        self.average = [p.detach().clone() for p in self.parameters]
        self.rate, self.csv_path = rate, csv_path
        self.rows: list[dict] = []

    @staticmethod
    def csv_path_of(out: Path, rate: float) -> Path:
        """:return: ``out``'s path with ``-avg<rate digits>`` before its ``_seed<N>`` if any (rate 0.01: ``-avg001``)."""
        lane, seed_mark, seed = out.stem.rpartition("_seed") if "_seed" in out.stem else (out.stem, "", "")
        return out.with_name(f"{lane}-avg{f'{rate:f}'.rstrip('0').replace('.', '')}{seed_mark}{seed}{out.suffix}")

    @th.no_grad()
    def update(self) -> None:
        th._foreach_lerp_(self.average, [p.detach() for p in self.parameters], self.rate)

    @th.no_grad()
    def swap(self) -> None:
        """Exchange the actor's weights and the average's (twice: as they were)."""
        for parameter, average in zip(self.parameters, self.average):
            own = parameter.detach().clone()
            parameter.copy_(average)
            average.copy_(own)


class ScaledRewards(VecEnvWrapper):
    """The training env's rewards times ``scale`` (the evaluations stay on the unscaled task): a task in another unit."""

    def __init__(self, venv: VecEnv, scale: float):
        super().__init__(venv)
        self.scale = scale

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        observations, rewards, dones, infos = self.venv.step_wait()
        return observations, rewards * self.scale, dones, infos


def parse_overrides(pairs: list[str]) -> dict:
    """``key=value`` pairs, values parsed as YAML (``batch_size=1024``, ``policy_kwargs="dict(...)"``)."""
    overrides = {}
    for pair in pairs:
        key, value = pair.split("=", 1)
        overrides[key] = yaml.safe_load(value)
    return overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=sorted(ALGOS), required=True)
    parser.add_argument("--env", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget-seconds", type=float, default=1800.0, help="training wall-clock budget")
    parser.add_argument("--timesteps", type=int, default=None, help="transitions budget (default: the entry's n_timesteps)")
    parser.add_argument("--eval-every", type=float, default=60.0, help="seconds of training between evaluations")
    parser.add_argument(
        "--eval-every-transitions", type=int, default=None, help="evaluate every N transitions instead (over all envs)"
    )
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--vec-env", choices=["dummy", "subproc"], default="dummy")
    parser.add_argument(
        "--hyperparams-file",
        choices=["cpu", "gpu", "simbav2", "simbav2_gpu"],
        default="cpu",
        help="the package's file (FastTD3, FastSAC; see sb3_fasttd3.zoo.VARIANTS)",
    )
    parser.add_argument(
        "--preset",
        choices=["cpu"],
        default=None,
        help="FastTD3/FastSAC: no entry, the algorithm's defaults with sb3_fasttd3.presets' settings (nothing per task)",
    )
    parser.add_argument(
        "--reward-scale", type=float, default=None, help="multiply the training rewards by this (evaluated unscaled)"
    )
    parser.add_argument(
        "--eval-averaged-actor",
        type=float,
        nargs="*",
        default=[],
        metavar="RATE",
        help="FastTD3/FastSAC: also evaluate a Polyak average of the actor's weights at each RATE per vector step",
    )
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override hyperparameters")
    parser.add_argument(
        "--log-dir",
        type=Path,
        default=None,
        help="write SB3's logs (train/ diagnostics at every evaluation) as progress.csv and TensorBoard events here",
    )
    parser.add_argument(
        "--save-model", type=Path, default=None, help="save the trained model here (SB3's zip) when the budget is spent"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="CSV path (default: benchmarks/results/<env>/<algo>_seed<seed>.csv)"
    )
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    if args.preset == "cpu":
        entry, hyperparams = "sb3_fasttd3.presets.CPU", dict(n_envs=CPU_N_ENVS, n_timesteps=10**8, **CPU)
    else:
        entry, hyperparams = load_hyperparams(args.algo, args.env, args.hyperparams_file)
    hyperparams.update(parse_overrides(args.set))
    n_envs = int(hyperparams.get("n_envs", 1))
    timesteps = args.timesteps or int(float(hyperparams["n_timesteps"]))
    out = args.out or Path(__file__).parent / "results" / args.env.replace("/", "-") / f"{args.algo}_seed{args.seed}.csv"
    out.parent.mkdir(parents=True, exist_ok=True)

    n_eval_envs = min(args.eval_episodes, 10)
    vec_env_kwargs = {"start_method": "fork"} if args.vec_env == "subproc" else None
    vec_env_cls = SubprocVecEnv if args.vec_env == "subproc" else DummyVecEnv
    env = make_env(args.env, n_envs, args.seed, args.threads, vec_env_cls, vec_env_kwargs)
    if args.reward_scale is not None:
        env = ScaledRewards(env, args.reward_scale)
    eval_env = make_env(args.env, n_eval_envs, args.seed + 10_000, args.threads)
    kwargs = to_constructor_kwargs(hyperparams, env.action_space.shape[0])
    model = ALGOS[args.algo](hyperparams.get("policy", "MlpPolicy"), env, seed=args.seed, verbose=0, **kwargs)

    launcher = f"torchrun --nproc_per_node={launched_ranks()}" if launched_ranks() > 1 else "python"
    metadata = {
        "command": " ".join([launcher, *sys.argv]),
        "algo": args.algo,
        "env": args.env,
        "seed": args.seed,
        "hyperparams_entry": entry,
        "hyperparams": {key: str(value) for key, value in hyperparams.items()},
        "n_envs": n_envs,
        "ranks": launched_ranks(),
        "vec_env": args.vec_env,
        "reward_scale": args.reward_scale,
        "budget_seconds": args.budget_seconds,
        "timesteps_budget": timesteps,
        "machine": machine_info(),
        "commit": code_version(),
    }
    if is_main_process():
        out.with_suffix(".json").write_text(json.dumps(metadata, indent=2))
    if args.log_dir is not None and launched_ranks() == 1:
        model.set_logger(configure(str(args.log_dir), ["csv", "tensorboard"]))
    callback = WallClockEvaluation(
        eval_env,
        args.budget_seconds,
        args.eval_every,
        args.eval_episodes,
        out,
        dump_logs=args.log_dir is not None,
        every_transitions=args.eval_every_transitions,
        averaged_actor_rates=tuple(args.eval_averaged_actor),
    )
    # With --log-dir, logs are written at the evaluations only (SB3's log_interval would take the episode means away)
    model.learn(timesteps, callback=callback, **(dict(log_interval=None) if args.log_dir is not None else {}))
    if is_main_process():
        metadata["final"] = callback.rows[-1]
        out.with_suffix(".json").write_text(json.dumps(metadata, indent=2))
        for averaged in callback.averaged_actors:
            evaluated = {"evaluated": f"a Polyak average of the actor's weights, rate {averaged.rate} per vector step"}
            averaged_metadata = {**metadata, **evaluated, "final": averaged.rows[-1]}
            averaged.csv_path.with_suffix(".json").write_text(json.dumps(averaged_metadata, indent=2))
        if args.save_model is not None:
            model.save(args.save_model)


if __name__ == "__main__":
    main()
