# @package _global_
# The quadruped sample-efficiency and forgetting experiment, finetuning at the 100k point
# (docs/results.md): RND and RND+SR from their 100k-frame runs' snapshots on the 4 quadruped
# tasks, 3 seeds = 24 runs, with the forgetting measures (KL from the pretrained policy, intrinsic
# return at 10k). The 0k point is efficiency_quadruped_finetune_scratch.
snapshot_ts: 100000
forgetting: true
checkpoint_every_frames: 10000
pretrain_dir: ${root_dir}/efficiency_quadruped/pretrain
run_dir: ${root_dir}/efficiency_quadruped/finetune/${task}/${run_name:${agent.name},${sr}}/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}

hydra:
  sweep:
    subdir: efficiency_quadruped/finetune/${task}/${run_name:${agent.name},${sr}}/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}
  sweeper:
    params:
      agent: rnd
      sr: "off,on"
      task: quadruped_walk,quadruped_run,quadruped_stand,quadruped_jump
      seed: 0,1,2
