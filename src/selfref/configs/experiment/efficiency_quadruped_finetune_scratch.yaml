# @package _global_
# The quadruped sample-efficiency experiment, the 0k point (docs/results.md): DDPG and DDPG+SR
# from scratch on the 4 quadruped tasks, 3 seeds = 24 runs (filed as pt0).
checkpoint_every_frames: 10000
run_dir: ${root_dir}/efficiency_quadruped/finetune/${task}/${run_name:${agent.name},${sr}}/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}

hydra:
  sweep:
    subdir: efficiency_quadruped/finetune/${task}/${run_name:${agent.name},${sr}}/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}
  sweeper:
    params:
      agent: ddpg
      sr: "off,on"
      task: quadruped_walk,quadruped_run,quadruped_stand,quadruped_jump
      seed: 0,1,2
