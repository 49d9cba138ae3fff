# @package _global_
# Model-capacity ablation, finetuning (docs/sweeps.md): the ten baselines with hidden_dim 1024
# from their 2M-frame snapshots, 12 tasks x 8 seeds = 960 runs, filed under <root_dir>/hidden<dim>/.
snapshot_ts: 2000000
pretrain_dir: ${root_dir}/hidden${ddpg.hidden_dim}/pretrain
run_dir: ${root_dir}/hidden${ddpg.hidden_dim}/finetune/${task}/${run_name:${agent.name},${sr}}/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}

hydra:
  sweep:
    subdir: hidden${ddpg.hidden_dim}/finetune/${task}/${run_name:${agent.name},${sr}}/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}
  sweeper:
    params:
      agent: aps,apt,cic,diayn,disagreement,icm,moss,proto,rnd,smm
      sr: "off"
      ddpg.hidden_dim: 1024
      task: >-
        walker_stand,walker_walk,walker_run,walker_flip,
        quadruped_walk,quadruped_run,quadruped_stand,quadruped_jump,
        jaco_reach_top_left,jaco_reach_top_right,jaco_reach_bottom_left,jaco_reach_bottom_right
      seed: 0,1,2,3,4,5,6,7
