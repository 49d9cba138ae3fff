# @package _global_
# Ablation on the reference vector, finetuning (docs/sweeps.md): each mode from its own 2M-frame
# snapshot, 4 modes x 4 quadruped tasks x 3 seeds = 48 runs.
snapshot_ts: 2000000

hydra:
  sweeper:
    params:
      agent: rnd
      sr: "on"
      sr.mode: query,nn,random,noise
      task: quadruped_walk,quadruped_run,quadruped_stand,quadruped_jump
      seed: 0,1,2
