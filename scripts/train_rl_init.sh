#!/usr/bin/env bash
# The RL-from-scratch policy (policies/rl_init.pt): PPO (--algo rl) at the train defaults on Init, on the
# lightweight backend, then its evaluation on held-out seeds on both backends, and the learning curve.
# See docs/learning_results.md for what each produced. Usage: scripts/train_rl_init.sh [WORK_DIR] [STEPS] [SEED]
set -euo pipefail
work=${1:-runs/rl_init}
steps=${2:-150016}
seed=${3:-0}
export OMP_NUM_THREADS=1      # one torch thread, as the committed run
mkdir -p "$(dirname "$work")"
resume=$([ -f "$work/training_state.pt" ] && echo --resume || true)   # a killed or finished run goes on
agpnet train --algo rl --scenario init --total-steps "$steps" --backend light --seed "$seed" --out "$work" $resume
python scripts/learning_curve.py "$work" --out "$work/curve.png" --csv "$work/curve.csv" \
    --title "PPO from scratch on Init (light backend): training episodes"
for backend in light taichi; do
    agpnet evaluate --policy "$work/checkpoint.pt" snp random --scenario init --episodes 50 --seed 5000 \
        --backend "$backend" --json "$work/eval_$backend.json"
done
# rl_mix (policies/rl_mix.pt): the policy above fine-tuned on Edge, Init and Continuous together (docs/learning_results.md),
# then the goal check on fresh Taichi seeds against SnP.
mix=${work%/*}/rl_mix
resume=$([ -f "$mix/training_state.pt" ] && echo --resume || true)
AGPNET_CPU_THREADS=1 agpnet train --algo rl --init "$work/checkpoint.pt" --scenario edge init continuous \
    --total-steps 102400 --backend light --lr 1e-4 --seed "$seed" --out "$mix" $resume
agpnet evaluate --policy snp "$mix/checkpoint.pt" --scenario init continuous edge --episodes 150 --seed 11000 \
    --json "$mix/goal_taichi_11000.json"
agpnet paired "$mix/goal_taichi_11000.json" --baseline snp
