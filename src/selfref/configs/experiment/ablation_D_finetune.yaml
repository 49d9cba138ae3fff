# @package _global_
# Scaling ablation of SR, finetuning (docs/sweeps.md): each sr.D from its own 2M-frame
# snapshot, 4 values x 4 quadruped tasks x 3 seeds = 48 runs.
snapshot_ts: 2000000

hydra:
  sweeper:
    params:
      agent: rnd
      sr: "on"
      sr.D: 1,3,5,10
      task: quadruped_walk,quadruped_run,quadruped_stand,quadruped_jump
      seed: 0,1,2
