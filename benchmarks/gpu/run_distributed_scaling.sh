#!/usr/bin/env bash
# Data-parallel scaling on a machine of several GPUs (NCCL), a plan until run: the update's samples/s of the
# paper's networks (batch 4096 and 32768 per rank) in one process and in N ranks, the gradient all-reduce's
# share of the step, and the plan of benchmarks/README.md ("Data-parallel scaling") with the TFLOP/s one GPU
# measures here in place of the assumed 200.
#   bash benchmarks/gpu/run_distributed_scaling.sh [ranks]     (default: every GPU of the machine)
# Needs the package and its dependencies importable (on a bare machine: the wheels of benchmarks/gpu/).
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${OUT:-benchmarks/results/gpu}"
mkdir -p "$out"
ranks="${1:-$(nvidia-smi -L | wc -l)}"
nvidia-smi topo -m > "$out/nvidia-smi-topo.txt" 2>&1 || true
python benchmarks/distributed_scaling.py --device cuda --ranks "$ranks" --threads 4 --configs paper-4096 paper-32768 \
    --steps 100 | tee "$out/distributed_scaling_cuda.md"
# The achieved TFLOP/s of one GPU (fp32 eager, as the measured rows): the plan's --gpu-tflops
python - "$out/distributed_scaling_cuda.md" <<'PY' | tee -a "$out/distributed_scaling_cuda.md"
import re, sys
sys.path.insert(0, "benchmarks")
from update_throughput import CONFIGS, gradient_step_flops
rows = open(sys.argv[1]).read()
for name in ("paper-4096", "paper-32768"):
    match = re.search(rf"\| {name} \| \d+ \| 1 \| ([\d,]+) \|", rows)
    if match:
        samples = float(match.group(1).replace(",", ""))
        print(f"{name}: one GPU achieves {samples * gradient_step_flops(CONFIGS[name]) / 1e12:.1f} TFLOP/s (fp32 eager)")
PY
