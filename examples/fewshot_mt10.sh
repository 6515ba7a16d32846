#!/usr/bin/env bash
# The data-efficient setting on Meta-World: MT10 experts, 10% of the episodes of each task,
# arvrm trained on CPU on robot data only (human_branch=none: no human dataset here), evaluated
# with the training and with held-out paraphrased instructions.
# Run from the repository root after `make setup` (or in any env with lerobot_policy_arvrm installed).
# Smaller runs: EPISODES_PER_TASK, STEPS and EVAL_EPISODES (per task) override the sizes.
set -euo pipefail
export HF_HUB_OFFLINE=1 MUJOCO_GL=egl OMP_WAIT_POLICY=PASSIVE
OUT=${OUT:-outputs/fewshot_mt10}
EPISODES_PER_TASK=${EPISODES_PER_TASK:-20}
STEPS=${STEPS:-2000}
EVAL_EPISODES=${EVAL_EPISODES:-8}

arvrm-collect-metaworld --tasks mt10 --episodes-per-task "$EPISODES_PER_TASK" --resolution 128 --root "$OUT/data" \
    --repo-id local/mt10
EPISODES=$(arvrm-fewshot-split --root "$OUT/data" --fraction 0.1 --seed 0)
lerobot-train --config_path=configs/policy/arvrm_small_cpu.json --policy.human_branch=none \
    --dataset.repo_id=local/mt10 --dataset.root="$OUT/data" --dataset.episodes="$EPISODES" \
    --output_dir="$OUT/train" --steps="$STEPS" --save_freq="$STEPS"
for env in metaworld_mt10 metaworld_mt10_paraphrase; do
    lerobot-eval --policy.path="$OUT/train/checkpoints/last/pretrained_model" \
        --config_path="configs/env/$env.json" --policy.device=cpu --eval.n_episodes="$EVAL_EPISODES" \
        --output_dir="$OUT/eval_$env"
done
