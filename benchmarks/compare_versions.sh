#!/usr/bin/env bash
# The update throughput of two versions of the package, measured in alternating processes (a slow spell of
# the shared machine then hits both): this checkout against a git revision, each with its own
# benchmarks/update_throughput.py. Modes are paired by position; the revision's may be named apart when
# its mode names differ (e.g. the same kernels under another name).
#   bash benchmarks/compare_versions.sh REV ROUNDS CONFIG... -- MODE... [-- BASELINE_MODE...]
#   bash benchmarks/compare_versions.sh 279e5f4 3 paper-4096 cpu-halfcheetah -- "fp32 eager" -- "fp32 eager, unfused"
set -euo pipefail
cd "$(dirname "$0")/.."
rev="$1"; rounds="$2"; shift 2
configs=(); modes=(); baseline_modes=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do configs+=("$1"); shift; done
[ $# -gt 0 ] && shift
while [ $# -gt 0 ] && [ "$1" != "--" ]; do modes+=("$1"); shift; done
[ $# -gt 0 ] && shift
baseline_modes=("$@")
[ ${#baseline_modes[@]} -gt 0 ] || baseline_modes=("${modes[@]}")

baseline="$(mktemp -d)/baseline"
git worktree add --detach --quiet "$baseline" "$rev"
trap 'git worktree remove --force "$baseline"' EXIT

echo "| round | version | config | mode | samples/s |"
echo "|---|---|---|---|---|"
for round in $(seq "$rounds"); do
    for version in "$rev" "this checkout"; do
        root="$PWD"; version_modes=("${modes[@]}")
        if [ "$version" = "$rev" ]; then root="$baseline"; version_modes=("${baseline_modes[@]}"); fi
        for config in "${configs[@]}"; do
            PYTHONPATH="$root" OMP_NUM_THREADS=1 python "$root/benchmarks/update_throughput.py" --threads 1 \
                --configs "$config" --modes "${version_modes[@]}" --min-seconds 3 |
                awk -F'|' -v round="$round" -v version="$version" '$4 ~ /eager|compile/ && $2 !~ /SB3/ {
                    printf "| %s | %s |%s|%s|%s|\n", round, version, $2, $4, $5 }'
        done
    done
done
