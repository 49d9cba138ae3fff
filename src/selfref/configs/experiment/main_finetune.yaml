# @package _global_
# The paper's main grid, finetuning (section 5.1; docs/sweeps.md): 10 URL methods x SR off/on
# x 12 URLB tasks x 8 seeds = 1920 runs of 100k frames, each from its own method's, SR setting's,
# domain's and seed's 2M-frame snapshot (main_pretrain).
#
#   selfref sweep main                              main_pretrain, then this
#   selfref finetune -m +experiment=main_finetune   plain Hydra multirun (snapshots must exist)
snapshot_ts: 2000000

hydra:
  sweeper:
    params:
      agent: aps,apt,cic,diayn,disagreement,icm,moss,proto,rnd,smm
      sr: "off,on"
      task: >-
        walker_stand,walker_walk,walker_run,walker_flip,
        quadruped_walk,quadruped_run,quadruped_stand,quadruped_jump,
        jaco_reach_top_left,jaco_reach_top_right,jaco_reach_bottom_left,jaco_reach_bottom_right
      seed: 0,1,2,3,4,5,6,7
