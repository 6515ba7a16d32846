#!/usr/bin/env bash
# The data-efficient setting on Meta-World: MT10 experts, 10% of the episodes of each task,
# arvrm trained on CPU, evaluated with the training and with held-out paraphrased instructions.
# Run from the repository root after `make setup` (or in any env with lerobot_policy_arvrm installed).
set -euo pipefail
export HF_HUB_OFFLINE=1 MUJOCO_GL=egl OMP_WAIT_POLICY=PASSIVE
OUT=${OUT:-outputs/fewshot_mt10}

arvrm-collect-metaworld --tasks mt10 --episodes-per-task 20 --resolution 128 --root "$OUT/data" --repo-id local/mt10
EPISODES=$(arvrm-fewshot-split --root "$OUT/data" --fraction 0.1 --seed 0)
lerobot-train --config_path=configs/policy/arvrm_small_cpu.json --dataset.repo_id=local/mt10 \
    --dataset.root="$OUT/data" --dataset.episodes="$EPISODES" --output_dir="$OUT/train" --steps=2000
for env in metaworld_mt10 metaworld_mt10_paraphrase; do
    lerobot-eval --policy.path="$OUT/train/checkpoints/last/pretrained_model" \
        --config_path="configs/env/$env.json" --policy.device=cpu --output_dir="$OUT/eval_$env"
done
