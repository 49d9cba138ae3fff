# @package _global_
# The paper's main grid, pretraining (section 5.1; docs/sweeps.md): 10 URL methods x SR off/on
# x 3 URLB domains x 8 seeds = 480 reward-free runs of 2M frames.
#
#   selfref sweep main                              pretrain, then main_finetune from the snapshots
#   selfref pretrain -m +experiment=main_pretrain   the same pretraining as a plain Hydra multirun
#
# Snapshots at 50k too, so that the pretraining-budget ablation reuses these runs.
snapshots: [50000, 100000, 500000, 1000000, 2000000]

hydra:
  sweeper:
    params:
      agent: aps,apt,cic,diayn,disagreement,icm,moss,proto,rnd,smm
      sr: "off,on"
      domain: walker,quadruped,jaco
      seed: 0,1,2,3,4,5,6,7
