# @package _global_
# Ablation on the reference vector (section 6, Efficacy of the query module; docs/sweeps.md):
# RND+SR on quadruped with the learned query (the paper's SR), the current state's nearest
# neighbours, uniformly drawn states, or N(0, 1) noise; 4 modes x 3 seeds = 12 runs of 2M frames
# (the query runs are main_pretrain's).
snapshots: [50000, 100000, 500000, 1000000, 2000000]   # as main_pretrain's

hydra:
  sweeper:
    params:
      agent: rnd
      sr: "on"
      sr.mode: query,nn,random,noise
      domain: quadruped
      seed: 0,1,2
