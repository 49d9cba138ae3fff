# @package _global_
# Scaling ablation of SR (section 6, Scaling hyperparameters; docs/sweeps.md): RND+SR on
# quadruped with the number of neighbours k (default 10);
# sr.k in {1,5,10,20} x 3 seeds = 12 runs of 2M frames (the default's are main_pretrain's).
snapshots: [50000, 100000, 500000, 1000000, 2000000]   # as main_pretrain's

hydra:
  sweeper:
    params:
      agent: rnd
      sr: "on"
      sr.k: 1,5,10,20
      domain: quadruped
      seed: 0,1,2
