# @package _global_
# Ablation "pretraining steps vs. performance" (section 6, PT-FT sample efficiency; docs/sweeps.md):
# RND and RND+SR on quadruped, 3 seeds = 6 runs of 2M frames with a snapshot at every budget.
# These are main_pretrain's runs (same settings, same directories): after `selfref sweep main`
# they are already finished and skipped.
snapshots: [50000, 100000, 500000, 1000000, 2000000]

hydra:
  sweeper:
    params:
      agent: rnd
      sr: "off,on"
      domain: quadruped
      seed: 0,1,2
