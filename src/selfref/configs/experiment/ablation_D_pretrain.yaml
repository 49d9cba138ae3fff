# @package _global_
# Scaling ablation of SR (section 6, Scaling hyperparameters; docs/sweeps.md): RND+SR on
# quadruped with the length D of each retrieved trajectory (default 5);
# sr.D in {1,3,5,10} x 3 seeds = 12 runs of 2M frames (the default's are main_pretrain's).
snapshots: [50000, 100000, 500000, 1000000, 2000000]   # as main_pretrain's

hydra:
  sweeper:
    params:
      agent: rnd
      sr: "on"
      sr.D: 1,3,5,10
      domain: quadruped
      seed: 0,1,2
