# @package _global_
# Ablation "pretraining steps vs. performance", the 0-frame point (docs/sweeps.md): no pretraining,
# i.e. DDPG and DDPG+SR from scratch, 4 quadruped tasks x 3 seeds = 24 runs (filed as pt0).
hydra:
  sweeper:
    params:
      agent: ddpg
      sr: "off,on"
      task: quadruped_walk,quadruped_run,quadruped_stand,quadruped_jump
      seed: 0,1,2
