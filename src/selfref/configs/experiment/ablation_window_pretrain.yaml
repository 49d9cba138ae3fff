# @package _global_
# Scaling ablation of SR (section 6, Scaling hyperparameters; docs/sweeps.md): RND+SR on
# quadruped with the context window of retrievable states (default 100k; 1M = the whole
# replay); sr.window in {10000,50000,100000,1000000} x 3 seeds = 12 runs of 2M frames (the
# default's are main_pretrain's).
snapshots: [50000, 100000, 500000, 1000000, 2000000]   # as main_pretrain's

hydra:
  sweeper:
    params:
      agent: rnd
      sr: "on"
      sr.window: 10000,50000,100000,1000000
      domain: quadruped
      seed: 0,1,2
