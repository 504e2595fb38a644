#!/usr/bin/env bash
# Retrain every shipped model from scratch with the recipes the bundled ones were trained with, then
# evaluate them as docs/ does. From a clone, after `pip install -e ".[dev]"`:
#
#     bash scripts/retrain_all.sh [OUT]          # everything under OUT (default runs/retrain)
#     DRY_RUN=1 bash scripts/retrain_all.sh      # print the commands only
#
# Stages resume: every `train` command continues from the checkpoints in its --out, so an interrupted
# script can simply be run again. On the 2-core CPU the bundled models were trained on: demos ~1 h, each
# transformer policy ~20 min and the MLP ~7 min (bf16 on AMX cores; set POLICY_PRECISION=fp32 on CPUs
# without bf16 matrix units, where it is the faster one), each fold predictor ~25 min, the evaluations
# ~1.5 h. The shipped weights are the picks below (made on the validation demos); the recipes are in
# docs/suite.md and docs/predictor.md.
# No DexFuture policy (trained on predicted targets) is bundled yet: its two PPO stages run last, with
# the recipe of docs/hierarchy.md, and Table 1 evaluates it beside the rest.
set -euo pipefail

OUT=${1:-runs/retrain}
POLICY_PRECISION=${POLICY_PRECISION:-bf16}
WORKERS=${WORKERS:-2}

run() {
    echo "+ $*"
    if [ -z "${DRY_RUN:-}" ]; then "$@"; fi
}

# 1. demos: training (seeds 0-39), validation (500-523) and test (1000-1023) seeds never overlap
run dexfuture demos generate --tasks all --per-task 40 --seed 0 --no-rgb --workers "$WORKERS" --out "$OUT/demos/train40"
run dexfuture demos generate --tasks all --per-task 24 --seed 500 --no-rgb --workers "$WORKERS" --out "$OUT/demos/val24"
run dexfuture demos generate --tasks all --per-task 24 --seed 1000 --no-rgb --workers "$WORKERS" --out "$OUT/demos/test24"
run dexfuture demos generate --tasks all --per-task 20 --seed 0 --workers "$WORKERS" --out "$OUT/demos/rgb_train"
run dexfuture demos generate --tasks all --per-task 8 --seed 1000 --workers "$WORKERS" --out "$OUT/demos/rgb_test"

# 2. the three tracking policies (Table 1's oracle block): one recipe and budget, the six training tasks
TRAIN_TASKS=cut_bread,pour_mug,shear_paper,stir_bowl,wipe_board_big,wipe_board_small
#    (--anchor 0.1: the PPO loss's pull of the action mean back to action 0, the PD floor; docs/suite.md)
R=(--data "$OUT/demos/train40" --tasks "$TRAIN_TASKS" --iterations 400 --num-envs 32 --horizon 32 --minibatch 512
   --epochs 2 --first-frame-start 0.5 --checkpoint-every 25 --seed 0 --anchor 0.1)
run dexfuture train policy "${R[@]}" --arch linktf --target demo --critic mlp --precision "$POLICY_PRECISION" \
    --out "$OUT/runs/linktf_demo"
run dexfuture train policy "${R[@]}" --arch linktf --target none --critic mlp --precision "$POLICY_PRECISION" \
    --out "$OUT/runs/linktf_none"
run dexfuture train policy "${R[@]}" --arch mlp --target demo --precision fp32 --out "$OUT/runs/mlp_demo"
for name in linktf_demo linktf_none mlp_demo; do
    run dexfuture train average --run "$OUT/runs/$name" --first 300 --last 400 --out "$OUT/runs/${name}_avg300_400"
    # validation: iteration 250, iteration 400 and the tail mean, on demos no run trained on
    run dexfuture eval compare --data "$OUT/demos/val24" --split all --episodes 24 --no-video \
        --out "$OUT/val/$name" --policies "$OUT/runs/$name/checkpoints/iter_000250,$OUT/runs/$name/checkpoints/iter_000400,$OUT/runs/${name}_avg300_400"
done
# the shipped picks (on validation): iteration 250 of the demo-target rows, the tail mean of the no-target
# transformer (every candidate of it 0 %)
LINKTF_DEMO="$OUT/runs/linktf_demo/checkpoints/iter_000250"
LINKTF_NONE="$OUT/runs/linktf_none_avg300_400"
MLP_DEMO="$OUT/runs/mlp_demo/checkpoints/iter_000250"

# 3. the two fold predictors (each task answered by the fold that never saw it) and their bf16 exports
FOLD_A=cut_bread,pour_mug,shear_paper,wipe_board_big
FOLD_B=cut_apple,shear_paper_b,stir_bowl,wipe_board_small
C=(--data "$OUT/demos/rgb_train" --steps 300 --batch-size 32 --checkpoint-every 100 --seed 0 --hidden-dim 256
   --num-layers 3 --lr 4e-4 --warmup-steps 30)
run dexfuture train predictor "${C[@]}" --tasks "$FOLD_A" --out "$OUT/runs/foldA"
run dexfuture train predictor "${C[@]}" --tasks "$FOLD_B" --out "$OUT/runs/foldB"
run dexfuture train export-predictor --predictor "$OUT/runs/foldA" --out "$OUT/runs/foldA_export"
run dexfuture train export-predictor --predictor "$OUT/runs/foldB" --out "$OUT/runs/foldB_export"
FOLDS="$OUT/runs/foldA_export,$OUT/runs/foldB_export"

# 4. DexFuture's low level on predicted targets, from the demo-target transformer: stage 1 reads the
#    recorded demos' frames, stage 2 the frames rendered from the rollout (fully closed loop)
P=(--data "$OUT/demos/rgb_train" --tasks "$TRAIN_TASKS" --target predicted --predictors "$FOLDS"
   --predictor-role seen --num-envs 32 --horizon 32 --minibatch 512 --epochs 2 --first-frame-start 0.5
   --checkpoint-every 10 --seed 0 --precision "$POLICY_PRECISION")
run dexfuture train policy "${P[@]}" --predictor-inputs demo --init-policy "$LINKTF_DEMO" --iterations 200 \
    --out "$OUT/runs/dexfuture_stage1"
run dexfuture train policy "${P[@]}" --predictor-inputs live --init-policy "$OUT/runs/dexfuture_stage1" \
    --iterations 200 --out "$OUT/runs/dexfuture_stage2"

# 5. the tables, every row on the same test demos in one run
run dexfuture eval compare --data "$OUT/demos/test24" --split all --episodes 24 --no-video --out "$OUT/test/oracle" \
    --policies "$LINKTF_DEMO,$MLP_DEMO,$LINKTF_NONE" --markdown "$OUT/test/oracle.md"
run dexfuture eval predictor --data "$OUT/demos/rgb_test" --predictors "$FOLDS" --stride 8 --out "$OUT/test/table2"
run dexfuture eval table1 --data "$OUT/demos/test24" --predictors "$FOLDS" --episodes 24 --mlp "$MLP_DEMO" \
    --linktf "$LINKTF_DEMO" --linktf-none "$LINKTF_NONE" --dexfuture "$OUT/runs/dexfuture_stage2" \
    --async-predictor --out "$OUT/test/table1"
