#!/usr/bin/env bash
# The hybrids from one BC start, on the lightweight backend: SnP's episodes, a group-norm BC policy cloned from
# them (the start), rl+bc, rl+bc+cl and rl+bc with l_b = 0.1 fine-tuned from it on Random at the train defaults,
# and a second try (rl+bc and rl+bc+cl on Edge, Init and Continuous with lr 1e-4 and l_b = 0.1), then all of them,
# SnP and the shipped policies on held-out seeds of the three scenarios on both backends, and the argmax-cycle
# counts. See docs/learning_results.md for what each produced.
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
fine_tune() {  # NAME ALGO SCENARIOS [FLAGS...]
    local run="$work/$1" algo=$2 scenarios=$3
    shift 3
    local resume=$([ -f "$run/training_state.pt" ] && echo --resume || true)
    agpnet train --algo "$algo" --init "$work/bc/checkpoint.pt" --dataset "$data" --scenario $scenarios \
        --total-steps "$steps" --backend light --seed "$seed" --out "$run" "$@" $resume
    python scripts/learning_curve.py "$run" --out "$run/curve.png" --csv "$run/curve.csv" \
        --title "$algo $* from BC on $scenarios (light backend): training episodes"
}
fine_tune rlbc rl+bc random
fine_tune rlbccl rl+bc+cl random
fine_tune rlbc_b01 rl+bc random --bc-coef 0.1
# the second try: the three paper scenarios at once (as rl_mix), a gentler lr and a tenth of the BC loss
fine_tune rlbc3 rl+bc "edge init continuous" --lr 1e-4 --bc-coef 0.1
fine_tune rlbccl3 rl+bc+cl "edge init continuous" --lr 1e-4 --bc-coef 0.1
fine_tune rlbccl_random rl+bc+cl random --lr 1e-4 --bc-coef 0.1   # the same on Random (ran on 2 torch threads)
policies=(snp "$work/bc/checkpoint.pt" "$work/rlbc/checkpoint.pt" "$work/rlbccl/checkpoint.pt"
          "$work/rlbc_b01/checkpoint.pt" agpnet rl_init)
for backend in light taichi; do
    agpnet evaluate --policy "${policies[@]}" --scenario init continuous edge --episodes 50 --seed 5000 \
        --backend "$backend" --json "$work/eval_$backend.json"
    agpnet paired "$work/eval_$backend.json" --baseline "$work/bc/checkpoint.pt" > "$work/paired_${backend}_vs_bc.md"
    agpnet paired "$work/eval_$backend.json" > "$work/paired_${backend}_vs_snp.md"
    agpnet evaluate --policy "$work/bc/checkpoint.pt" "$work/rlbccl_random/checkpoint.pt" --scenario init continuous \
        edge --episodes 50 --seed 5000 --backend "$backend" --json "$work/eval3_random_$backend.json"
    agpnet paired "$work/eval3_random_$backend.json" --baseline "$work/bc/checkpoint.pt" \
        > "$work/paired3_random_${backend}_vs_bc.md"
    agpnet evaluate --policy snp "$work/bc/checkpoint.pt" "$work/rlbc3/checkpoint.pt" "$work/rlbccl3/checkpoint.pt" \
        --scenario init continuous edge --episodes 50 --seed 5000 --backend "$backend" \
        --json "$work/eval3_$backend.json"
    agpnet paired "$work/eval3_$backend.json" --baseline "$work/bc/checkpoint.pt" > "$work/paired3_${backend}_vs_bc.md"
    agpnet paired "$work/eval3_$backend.json" > "$work/paired3_${backend}_vs_snp.md"
    agpnet evaluate --policy rl_mix --scenario init continuous edge --episodes 50 --seed 5000 --backend "$backend" \
        --json "$work/eval3_rlmix_$backend.json"
done
agpnet evaluate --policy "$work/bc/checkpoint.pt" "$work/rlbc/checkpoint.pt" --scenario init continuous edge \
    --episodes 50 --seed 5000 --backend light --sample --json "$work/eval_light_sample.json"
python scripts/argmax_cycles.py "${policies[@]:1}" > "$work/cycles_light.md"
python scripts/argmax_cycles.py "$work/bc/checkpoint.pt" "$work/rlbc3/checkpoint.pt" "$work/rlbccl3/checkpoint.pt" \
    > "$work/cycles3_light.md"
# the shipped-policy goal: 150 fresh seeds a scenario on Taichi
agpnet evaluate --policy snp agpnet rl_init --scenario init continuous edge --episodes 150 --seed 8000 \
    --backend taichi --num-envs 25 --json "$work/goal_taichi_8000.json"
agpnet paired "$work/goal_taichi_8000.json" > "$work/goal_paired_reward.md"
agpnet paired "$work/goal_taichi_8000.json" --metric time > "$work/goal_paired_time.md"
