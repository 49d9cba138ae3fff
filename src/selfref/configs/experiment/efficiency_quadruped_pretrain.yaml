# @package _global_
# The paper's quadruped sample-efficiency and forgetting experiment at the 100k point (section 6,
# "Pretraining steps vs performance" and "Policy change during finetuning"; docs/results.md):
# RND and RND+SR pretrain for 100k frames on quadruped, 3 seeds = 6 runs. They are runs of their
# own, not the 100k snapshots of 2M-frame runs (with SR the query module's learning rate anneals
# over the run's own length), so they are filed under <root_dir>/efficiency_quadruped/.
num_train_frames: 100010
snapshots: [100000]
checkpoint_every_frames: 10000
run_dir: ${root_dir}/efficiency_quadruped/pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}

hydra:
  sweep:
    subdir: efficiency_quadruped/pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}
  sweeper:
    params:
      agent: rnd
      sr: "off,on"
      domain: quadruped
      seed: 0,1,2
