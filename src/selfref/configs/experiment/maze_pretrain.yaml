# @package _global_
# The point_mass_maze comparison, pretraining (docs/maze.md): APT and APT + SR reward-free for
# 100k frames, 3 seeds = 6 runs, with snapshots at the quarters the figures look at and the final
# checkpoint kept (the query figures restore the runs from it).
#
#   selfref maze                                     these runs, the finetuning, then the figures
#   selfref sweep maze                               the runs alone (--launcher pool|slurm)
#
# `selfref maze --frames F --seeds N --agent A` overrides frames, seeds and agent here. Seeds
# come before sr, so that the first seed's SR run (which the finetuning needs) is among the
# first to run.
num_train_frames: 100000
snapshots: [25000, 50000, 75000, 100000]
keep_checkpoint: true

hydra:
  sweep:
    subdir: pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}
  sweeper:
    params:
      agent: apt
      domain: point_mass_maze
      seed: 0,1,2
      sr: "off,on"
