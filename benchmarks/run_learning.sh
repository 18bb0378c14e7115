#!/usr/bin/env bash
# The learning runs of benchmarks/README.md: two lanes side by side, one torch thread each
# (a 2-core machine: one core per run), results in benchmarks/results/<task>/.
#   bash benchmarks/run_learning.sh            # everything (about 2.5 hours on 2 cores)
#   bash benchmarks/run_learning.sh lane1      # one lane
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1

run() {  # algo env seed budget-seconds [eval-every]
    python benchmarks/learning.py --algo "$1" --env "$2" --seed "$3" --budget-seconds "$4" --eval-every "${5:-120}" --threads 1
}

lane1() {
    run td3 HalfCheetah-v5 0 3600
    run sac HalfCheetah-v5 0 1800
    run fasttd3 Humanoid-v5 0 3600
}

lane2() {
    run fasttd3 HalfCheetah-v5 0 600 60
    run fasttd3 HalfCheetah-v5 1 540 60
    run fasttd3 HalfCheetah-v5 2 540 60
    # The previous HalfCheetah entry (2 gradient steps of 2048), results/HalfCheetah-v5/fasttd3-2x2048_seed*.csv
    for seed in 0 1; do
        python benchmarks/learning.py --algo fasttd3 --env HalfCheetah-v5 --seed $seed --budget-seconds 1800 --eval-every 120 \
            --threads 1 --set gradient_steps=2 batch_size=2048 --out benchmarks/results/HalfCheetah-v5/fasttd3-2x2048_seed$seed.csv
    done
    run fasttd3 envpool/T1JoystickFlatTerrain-v1 0 1500
    run fasttd3 Hopper-v5 0 600 60
    run fasttd3 Walker2d-v5 0 600 60
    run fasttd3 Ant-v5 0 600 60
    run fasttd3 HumanoidStandup-v5 0 600 60
    # JAX on one core (it still took about 1.2 cores)
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" run fasttd3 playground/CheetahRun 0 600 60
}

case "${1:-all}" in
    lane1) lane1 ;;
    lane2) lane2 ;;
    all) lane1 & lane2 & wait ;;
esac
python benchmarks/plot.py
