#!/usr/bin/env bash
# The learning runs of benchmarks/README.md: two lanes side by side, one torch thread each
# (a 2-core machine: one core per run), results in benchmarks/results/<task>/.
#   bash benchmarks/run_learning.sh            # everything (about 6 hours on 2 cores)
#   bash benchmarks/run_learning.sh lane1      # one lane
#   bash benchmarks/run_learning.sh fastsac    # FastSAC against FastTD3 (about 1.5 hours)
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1

run() {  # algo env seed budget-seconds [eval-every]
    python benchmarks/learning.py --algo "$1" --env "$2" --seed "$3" --budget-seconds "$4" --eval-every "${5:-120}" --threads 1
}

variant() {  # label env seed budget-seconds eval-every key=value...: FastTD3 with other settings, as fasttd3-<label>
    local label=$1 env=$2 seed=$3 budget=$4 every=$5
    shift 5
    python benchmarks/learning.py --algo fasttd3 --env "$env" --seed "$seed" --budget-seconds "$budget" --eval-every "$every" \
        --threads 1 --set "$@" --out "benchmarks/results/$env/fasttd3-${label}_seed$seed.csv"
}

# env seed budget-seconds eval-every: the previous MuJoCo setting, 2 gradient steps of 2048
previous() { variant 2x2048 "$1" "$2" "$3" "$4" gradient_steps=2 batch_size=2048; }
# env seed budget-seconds: 8 envs with 2 gradient steps of 512 (tried, not adopted)
few_envs() { variant 8envs-2x512 "$1" "$2" "$3" 60 n_envs=8 gradient_steps=2 batch_size=512; }
# env seed budget-seconds: the shipped setting, compiled
compiled() { variant compile "$1" "$2" "$3" 60 compile=True; }

lane1() {
    run td3 HalfCheetah-v5 0 3600
    run td3 HalfCheetah-v5 1 2400
    run sac HalfCheetah-v5 0 1800
    run sac HalfCheetah-v5 1 1800
    run fasttd3 Humanoid-v5 0 3600
    run fasttd3 Humanoid-v5 1 3600
    for seed in 0 1 2; do few_envs HalfCheetah-v5 $seed 540; done
    for task in Hopper-v5 Walker2d-v5; do few_envs $task 0 600; done
    run td3 Hopper-v5 0 1800
    compiled HalfCheetah-v5 0 540
    compiled HalfCheetah-v5 2 540
}

lane2() {
    run fasttd3 HalfCheetah-v5 0 600 60
    for seed in 1 2 3 4; do run fasttd3 HalfCheetah-v5 $seed 540 60; done
    for seed in 0 1; do
        run fasttd3 Hopper-v5 $seed 600 60
        run fasttd3 Walker2d-v5 $seed 600 60
    done
    run fasttd3 Ant-v5 0 600 60
    # The previous MuJoCo setting (2 gradient steps of 2048), results/<task>/fasttd3-2x2048_seed*.csv
    for seed in 0 1; do
        previous HalfCheetah-v5 $seed 1800 120
    done
    for task in Hopper-v5 Walker2d-v5 Ant-v5; do previous $task 0 600 60; done
    run fasttd3 envpool/T1JoystickFlatTerrain-v1 0 1500
    run fasttd3 HumanoidStandup-v5 0 600 60
    # JAX on one core (it still took about 1.2 cores)
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" run fasttd3 playground/CheetahRun 0 600 60
    for seed in 3 4; do few_envs HalfCheetah-v5 $seed 540; done
    for task in Hopper-v5 Walker2d-v5; do few_envs $task 1 600; done
    run td3 Walker2d-v5 0 1800
    compiled HalfCheetah-v5 1 540
    # the same code uncompiled, beside compiled seed 2 (the same load), as fasttd3-eager
    variant eager HalfCheetah-v5 2 540 60 compile=False
}

# FastSAC against FastTD3: each pair side by side (one core each, the same load), FastTD3 as fasttd3-paired
fastsac_against_fasttd3() {
    for seed in 0 1 2; do
        run fastsac HalfCheetah-v5 $seed 540 60 &
        variant paired HalfCheetah-v5 $seed 540 60 &
        wait
    done
    run fastsac Humanoid-v5 0 3600 &
    variant paired Humanoid-v5 0 3600 120 &
    wait
}

case "${1:-all}" in
    lane1) lane1 ;;
    lane2) lane2 ;;
    fastsac) fastsac_against_fasttd3 ;;
    all) lane1 & lane2 & wait; fastsac_against_fasttd3 ;;
esac
python benchmarks/plot.py
