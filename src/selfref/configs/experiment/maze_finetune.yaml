# @package _global_
# The point_mass_maze comparison, finetuning (docs/maze.md): the first seed's APT + SR snapshot
# finetuned on a reach task, for the query module's figure after finetuning. Evaluation is not
# what that figure is about: one short one at the end. The final checkpoint is kept.
snapshot_ts: 100000
num_train_frames: 100000
eval_every_frames: 0
num_eval_episodes: 1
keep_checkpoint: true

hydra:
  sweep:
    subdir: finetune/${task}/${run_name:${agent.name},${sr}}/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}
  sweeper:
    params:
      agent: apt
      task: point_mass_maze_reach_top_left
      sr: "on"
      seed: 0
