# @package _global_
# Ablation "pretraining steps vs. performance", finetuning (docs/sweeps.md): RND and RND+SR from
# the 50k, 100k, 500k, 1M and 2M-frame snapshots, 4 quadruped tasks x 3 seeds = 120 runs; the
# 0-frame point (DDPG vs DDPG+SR from scratch) is ablation_budget_finetune_scratch.
hydra:
  sweeper:
    params:
      agent: rnd
      sr: "off,on"
      task: quadruped_walk,quadruped_run,quadruped_stand,quadruped_jump
      snapshot_ts: 50000,100000,500000,1000000,2000000
      seed: 0,1,2
