#!/usr/bin/env bash
# The learning runs of benchmarks/README.md: two lanes side by side, one torch thread each
# (a 2-core machine: one core per run), results in benchmarks/results/<task>/.
#   bash benchmarks/run_learning.sh            # everything (about 6 hours on 2 cores)
#   bash benchmarks/run_learning.sh lane1      # one lane
#   bash benchmarks/run_learning.sh fastsac    # FastSAC against FastTD3 (about 50 minutes)
#   bash benchmarks/run_learning.sh simbav2    # SimbaV2 against the MLP, with the soak run (about 40 minutes)
#   bash benchmarks/run_learning.sh defaults | shipped | rewardscale | sb3pairs | work | screen   # the lanes named below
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

# command run...: each run (a string of words) as `command CORE WORD...`, two at a time side by side, the first of a
# pair pinned to core 0 and the second to core 1
side_by_side() {
    local command=$1 runs=("${@:2}") i core
    for ((i = 0; i < ${#runs[@]}; i += 2)); do
        for core in 0 1; do
            [ -n "${runs[i + core]:-}" ] || continue
            # unquoted: a run's words are its arguments
            $command $core ${runs[i + core]} &
        done
        wait
    done
}

# core task seed transitions label [learning.py option...]: FastTD3's entry to `transitions`, evaluated every 10k
# transitions (10 deterministic episodes), pinned to `core` with one thread, as results/<task>/fasttd3-<label>_seed<N>
to_transitions() {
    local core=$1 task=$2 seed=$3 transitions=$4 label=$5
    taskset -c "$core" python benchmarks/learning.py --algo fasttd3 --env "$task" --seed "$seed" --timesteps "$transitions" \
        --budget-seconds 1000000 --eval-every-transitions 10000 --threads 1 \
        --out "benchmarks/results/$task/fasttd3-${label}_seed$seed.csv" "${@:6}"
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

# FastSAC against FastTD3: each pair side by side (one core each, the same load), FastTD3 as fasttd3-paired.
# Run on a CPU without bf16 matrix units (fp32, about half the AMX machine's transitions per second).
# Nothing in a run depends on its budget (constant learning rate, evaluations every 120 s), so a longer
# run read at 600 s is the 600 s run.
fastsac_against_fasttd3() {
    for seed in 0 1 2; do
        run fastsac HalfCheetah-v5 $seed 600 120 &
        variant paired HalfCheetah-v5 $seed 600 120 &
        wait
    done
    run fastsac Humanoid-v5 0 1200 &
    variant paired Humanoid-v5 0 1200 120 &
    wait
}
# SimbaV2 (hyperparams/fasttd3_simbav2.yml) against the MLP: the MLP runs are fastsac_against_fasttd3's
# fasttd3-paired ones (two 1-thread runs side by side); SimbaV2 runs side by side in the same way, its
# Humanoid run and HalfCheetah seed 2 beside the soak run (benchmarks/soak.py) to keep the load.
simbav2_against_mlp() {
    simba() { python benchmarks/learning.py --algo fasttd3 --env "$1" --seed "$2" --budget-seconds "$3" --eval-every 120 \
        --threads 1 --hyperparams-file simbav2 --out "benchmarks/results/$1/fasttd3-simbav2_seed$2.csv"; }
    simba HalfCheetah-v5 0 600 &
    simba HalfCheetah-v5 1 600 &
    wait
    { simba Humanoid-v5 0 1200; simba HalfCheetah-v5 2 600; } &
    python benchmarks/soak.py --algo fasttd3 --env HalfCheetah-v5 --minutes 30 --threads 1 &
    wait
}
# Learning across seeds (issue 20), on the fp32 machine (no bf16 matrix units), two runs side by side, one core each,
# with the train/ diagnostics in results/<task>/diagnostics/<label>_seed<N>/: the entry as it was (fp32), the critics
# started at 0 (init0, rejected), and 10000 random transitions before learning (ls10k, now the entry's), paired
# seed by seed.
reliability() {
    lane() {  # label env seed [key=value...]; 600 s unless budget=... is set for the call
        local label=$1 env=$2 seed=$3
        shift 3
        python benchmarks/learning.py --algo fasttd3 --env "$env" --seed "$seed" --budget-seconds "${budget:-600}" --eval-every 60 \
            --threads 1 --out "benchmarks/results/$env/fasttd3-${label}_seed$seed.csv" \
            --log-dir "benchmarks/results/$env/diagnostics/${label}_seed$seed" ${1:+--set "$@"}
    }
    init0='policy_kwargs="dict(net_arch=dict(pi=[256, 256], qf=[256, 256]), critic_initial_value=0.0)"'
    for seed in 2 0; do lane init0 HalfCheetah-v5 $seed "$init0" learning_starts=null & done
    wait
    for seed in 2 0 1 3 4; do
        lane ls10k HalfCheetah-v5 $seed learning_starts=10000 &
        lane fp32 HalfCheetah-v5 $seed learning_starts=null &  # the entry before learning_starts: 10000
        wait
    done
    for seed in 5 6 7; do
        lane ls10k HalfCheetah-v5 $seed learning_starts=10000 &
        lane fp32 HalfCheetah-v5 $seed learning_starts=null &
        wait
    done
    # Hopper and Walker2d: learning_starts=10000, then with 3-step returns (n3) or TD3's target policy noise (tpn02)
    lane ls10k Hopper-v5 0 learning_starts=10000 & lane ls10k Hopper-v5 1 learning_starts=10000 & wait
    lane ls10k Walker2d-v5 0 learning_starts=10000 & lane ls10k-n3 Hopper-v5 0 learning_starts=10000 n_steps=3 & wait
    lane ls10k-n3 Hopper-v5 1 learning_starts=10000 n_steps=3 & lane ls10k-tpn02 Hopper-v5 0 learning_starts=10000 target_policy_noise=0.2 & wait
    lane ls10k-n3 Walker2d-v5 0 learning_starts=10000 n_steps=3 & lane ls10k-tpn02 Hopper-v5 1 learning_starts=10000 target_policy_noise=0.2 & wait
    # The stalled HalfCheetah seeds again, saved, for benchmarks/normalizer_features.py (which features drifted)
    for seed in 2 7; do
        python benchmarks/learning.py --algo fasttd3 --env HalfCheetah-v5 --seed $seed --budget-seconds 600 --eval-every 60 \
            --threads 1 --out "benchmarks/results/HalfCheetah-v5/fasttd3-fp32-saved_seed$seed.csv" \
            --save-model "benchmarks/results/HalfCheetah-v5/models/fp32_seed$seed.zip" --set learning_starts=null &
    done
    wait
    # The shipped Hopper and Walker2d entries for 1800 s: do they leave the plateau with about 3x the updates?
    long() { budget=1800 lane "$@"; }
    long fp32 Hopper-v5 0 & long fp32 Walker2d-v5 0 & wait
    # Walker2d falls back after leaving the plateau, its deterministic policy far below its noisy one: TD3's target
    # policy smoothing (0.2, against the entry's 0.001) beside the entry, seeds 0-2, and on Hopper (tried, not adopted)
    long tpn02 Walker2d-v5 0 target_policy_noise=0.2 & long fp32 Walker2d-v5 1 & wait
    long tpn02 Walker2d-v5 1 target_policy_noise=0.2 & long tpn02 Hopper-v5 0 target_policy_noise=0.2 & wait
    long tpn02 Walker2d-v5 2 target_policy_noise=0.2 & long fp32 Walker2d-v5 2 & wait
}
# The eleven gymnasium MuJoCo v5 tasks
MUJOCO_V5=(InvertedPendulum-v5 InvertedDoublePendulum-v5 Reacher-v5 Pusher-v5 Swimmer-v5 Hopper-v5 HalfCheetah-v5
    Walker2d-v5 Ant-v5 Humanoid-v5 HumanoidStandup-v5)

# FastTD3 with its defaults (sb3_fasttd3.presets.CPU and 32 envs: no entry, no v_min/v_max, nothing per task) beside
# SB3's TD3 (RL Zoo's entry for the task, its -v4 one, or TD3's defaults with the zoo's MuJoCo noise), 600 s of
# training each, side by side, each pinned to its own core. Tasks: the arguments, or all eleven; seed: $SEED, or 0.
#   [SEED=1] bash benchmarks/run_learning.sh defaults [TASK...]
defaults_against_td3() {
    local tasks=("$@") seed=${SEED:-0}
    [ ${#tasks[@]} -gt 0 ] || tasks=("${MUJOCO_V5[@]}")
    for task in "${tasks[@]}"; do
        taskset -c 0 python benchmarks/learning.py --algo fasttd3 --preset cpu --env "$task" --seed "$seed" \
            --budget-seconds 600 --eval-every 60 --threads 1 --out "benchmarks/results/$task/fasttd3-defaults_seed$seed.csv" &
        taskset -c 1 python benchmarks/learning.py --algo td3 --env "$task" --seed "$seed" --budget-seconds 600 \
            --eval-every 60 --threads 1 --out "benchmarks/results/$task/td3-paired_seed$seed.csv" &
        wait
    done
    python benchmarks/defaults_table.py
}
# The shipped entries (hyperparams/fasttd3.yml) of the tasks that have one, in the defaults lane's harness: two tasks
# side by side, each pinned to its own core, 600 s each, for the table's "% of entry" column.
#   bash benchmarks/run_learning.sh shipped [TASK...]
shipped_entries() {
    local tasks=("$@")
    [ ${#tasks[@]} -gt 0 ] || tasks=(Hopper-v5 Walker2d-v5 HalfCheetah-v5 Ant-v5 Humanoid-v5 HumanoidStandup-v5)
    entry() {  # core task
        taskset -c "$1" python benchmarks/learning.py --algo fasttd3 --env "$2" --seed 0 --budget-seconds 600 \
            --eval-every 60 --threads 1 --out "benchmarks/results/$2/fasttd3-shipped_seed0.csv"
    }
    side_by_side entry "${tasks[@]}"
    python benchmarks/defaults_table.py
}
# FastTD3's defaults (as in the defaults lane) on a task whose training rewards are multiplied by 100 and by 0.01,
# side by side, each pinned to its own core, 300 s each (the unscaled task's defaults run solved by 180 s); the
# evaluations are on the unscaled task, to compare with the defaults lane's run: fasttd3-defaults-reward<scale>.
#   bash benchmarks/run_learning.sh rewardscale [TASK]
reward_scales() {
    local task=${1:-InvertedDoublePendulum-v5} core=0
    for scale in 100 0.01; do
        taskset -c $core python benchmarks/learning.py --algo fasttd3 --preset cpu --env "$task" --seed 0 \
            --budget-seconds 300 --eval-every 60 --threads 1 --reward-scale $scale \
            --out "benchmarks/results/$task/fasttd3-defaults-reward${scale}_seed0.csv" &
        core=1
    done
    wait
    python benchmarks/plot.py --tasks "$task" --lanes fasttd3-defaults-midpoint fasttd3-defaults-reward100 fasttd3-defaults-reward0.01 \
        --name rewardscale --at 180 300
}

# FastTD3 (its shipped entry) beside SB3's TD3 (3 seeds) and SAC (1 seed) with RL Zoo's entries, 1200 s of training
# each, the two runs of a pair side by side, each pinned to its own core; then each pair's ratio (pairs_table.py).
# About 21 minutes a pair, 12 pairs; $PAIRS (peer:seed ...) runs some of each task's pairs, e.g. PAIRS="td3:0".
#   [PAIRS="td3:0 td3:1 td3:2 sac:0"] bash benchmarks/run_learning.sh sb3pairs [TASK...]
sb3_pairs() {
    local tasks=("$@") pairs=(${PAIRS:-td3:0 td3:1 td3:2 sac:0})
    [ ${#tasks[@]} -gt 0 ] || tasks=(HalfCheetah-v5 Hopper-v5 Walker2d-v5)
    pair() {  # peer task seed
        taskset -c 0 python benchmarks/learning.py --algo fasttd3 --env "$2" --seed "$3" --budget-seconds 1200 \
            --eval-every 60 --threads 1 --out "benchmarks/results/$2/fasttd3-vs-$1_seed$3.csv" &
        taskset -c 1 python benchmarks/learning.py --algo "$1" --env "$2" --seed "$3" --budget-seconds 1200 \
            --eval-every 60 --threads 1 --out "benchmarks/results/$2/$1-vs-fasttd3_seed$3.csv" &
        wait
    }
    for task in "${tasks[@]}"; do
        for peer_seed in "${pairs[@]}"; do pair "${peer_seed%:*}" "$task" "${peer_seed#*:}"; done
    done
    python benchmarks/pairs_table.py
}
# task seed: whether the work lane's run has finished (its JSON has the final row)
work_done() { grep -qs '"final"' "benchmarks/results/$1/fasttd3-work_seed$2.json"; }
# The shipped entries per unit of work: evaluations every 10k transitions (10 deterministic episodes), HalfCheetah
# 8 seeds to 150k transitions, Hopper and Walker2d 5 seeds and Ant and Humanoid 2 seeds to 200k, two runs side by
# side, each pinned to its own core, as results/<task>/fasttd3-work_seed<N>.csv (a run that has finished, e.g. in
# the screen lane, is not run again). Tasks: the arguments, or all five.
#   bash benchmarks/run_learning.sh work [TASK...]
per_unit_of_work() {
    local tasks=" $* " runs=()
    todo() {  # task seed transitions
        [ "$tasks" = "  " ] || [[ $tasks == *" $1 "* ]] || return 0
        work_done "$1" "$2" || runs+=("$1 $2 $3")
    }
    for seed in 0 1 2 3 4 5 6 7; do todo HalfCheetah-v5 $seed 150000; done
    for task in Hopper-v5 Walker2d-v5; do for seed in 0 1 2 3 4; do todo $task $seed 200000; done; done
    for task in Ant-v5 Humanoid-v5; do for seed in 0 1; do todo $task $seed 200000; done; done
    work() { to_transitions "$1" "$2" "$3" "$4" work; }  # core task seed transitions
    side_by_side work "${runs[@]}"
    python benchmarks/plot.py --tasks HalfCheetah-v5 Hopper-v5 Walker2d-v5 Ant-v5 Humanoid-v5 --lanes fasttd3-work \
        --name work
}

# Screening a change to the shipped entry (issue 32's rule: kept only if it raises the worst seeds without lowering the
# median): the entry (as the work lane's fasttd3-work_seed<N>, reused there) beside the entry with key=value... (as
# fasttd3-screen-<label>_seed<N>), two runs side by side, each pinned to its own core, evaluations every 10k
# transitions to $TRANSITIONS (200k unless set; HalfCheetah's target is at 150k), with the train/ diagnostics in
# results/<task>/diagnostics/. Seeds: $SEEDS, or 0 1; an entry run that has finished is not run again.
#   [SEEDS="0 1"] [TRANSITIONS=150000] bash benchmarks/run_learning.sh screen LABEL TASK key=value...
screen_candidate() {
    local label=$1 task=$2 seeds=(${SEEDS:-0 1}) transitions=${TRANSITIONS:-200000} settings=("${@:3}") runs=() at=()
    one() {  # core label seed: the entry (work) or the candidate, with its train/ diagnostics
        local settings_of_run=()
        [ "$2" = work ] || settings_of_run=("${settings[@]}")
        to_transitions "$1" "$task" "$3" "$transitions" "$2" --log-dir "benchmarks/results/$task/diagnostics/$2_seed$3" \
            ${settings_of_run[0]:+--set "${settings_of_run[@]}"}
    }
    for seed in "${seeds[@]}"; do
        work_done "$task" "$seed" || runs+=("work $seed")
        runs+=("screen-$label $seed")
    done
    side_by_side one "${runs[@]}"
    for point in 100000 150000 200000; do ((point <= transitions)) && at+=($point); done
    python benchmarks/plot.py --tasks "$task" --lanes fasttd3-work "fasttd3-screen-$label" --name "screen-$label" \
        --at-transitions "${at[@]}"
}

case "${1:-all}" in
    lane1) lane1 ;;
    lane2) lane2 ;;
    fastsac) fastsac_against_fasttd3 ;;
    simbav2) simbav2_against_mlp ;;
    reliability) reliability ;;
    defaults) shift; defaults_against_td3 "$@"; exit ;;
    shipped) shift; shipped_entries "$@"; exit ;;
    rewardscale) shift; reward_scales "$@"; exit ;;
    sb3pairs) shift; sb3_pairs "$@"; exit ;;
    work) shift; per_unit_of_work "$@"; exit ;;
    screen) shift; screen_candidate "$@"; exit ;;
    all) lane1 & lane2 & wait; fastsac_against_fasttd3; simbav2_against_mlp ;;
esac
# The tables and plots of benchmarks/README.md: the Learning section's, then each comparison's own
python benchmarks/plot.py --lanes fasttd3 fasttd3-2x2048 fasttd3-8envs-2x512 fasttd3-compile fasttd3-eager td3 sac
python benchmarks/plot.py --tasks HalfCheetah-v5 Humanoid-v5 --lanes fastsac fasttd3-paired --name fastsac --at 600 1200
python benchmarks/plot.py --tasks HalfCheetah-v5 Humanoid-v5 --lanes fasttd3-simbav2 fasttd3-paired --name simbav2 --at 600 1200
