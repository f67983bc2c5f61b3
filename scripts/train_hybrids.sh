#!/usr/bin/env bash
# The hybrids from one BC start, on the lightweight backend: SnP's episodes, a group-norm BC policy cloned from
# them (the start), rl+bc and rl+bc+cl fine-tuned from it at the train defaults, then all of them and SnP on
# held-out seeds of the three scenarios. See docs/hybrids.md for what each produced.
# Usage: scripts/train_hybrids.sh [WORK_DIR] [RL_STEPS] [SEED]
set -euo pipefail
work=${1:-runs/hybrids}
steps=${2:-100352}
seed=${3:-0}
export OMP_NUM_THREADS=1 AGPNET_CPU_THREADS=1      # one thread each, as the committed run
mkdir -p "$work"
data="$work/snp150.npz"
[ -f "$data" ] || agpnet collect --policy snp --episodes 150 --seed 0 --backend light --out "$data"
[ -f "$work/bc/checkpoint.pt" ] || agpnet train --algo bc --norm group --dataset "$data" --total-steps 3000 \
    --seed "$seed" --backend light --out "$work/bc"
for algo in rl+bc rl+bc+cl; do
    run="$work/${algo//+/}"
    resume=$([ -f "$run/training_state.pt" ] && echo --resume || true)
    agpnet train --algo "$algo" --init "$work/bc/checkpoint.pt" --dataset "$data" --scenario random \
        --total-steps "$steps" --backend light --seed "$seed" --out "$run" $resume
    python scripts/learning_curve.py "$run" --out "$run/curve.png" --csv "$run/curve.csv" \
        --title "$algo from BC on Random (light backend): training episodes"
done
for backend in light taichi; do
    agpnet evaluate --policy snp "$work/bc/checkpoint.pt" "$work/rlbc/checkpoint.pt" "$work/rlbccl/checkpoint.pt" \
        --scenario init continuous edge --episodes 50 --seed 5000 --backend "$backend" \
        --json "$work/eval_$backend.json"
done
