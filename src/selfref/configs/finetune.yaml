# selfref finetune agent=<method> task=<task> snapshot_ts=<frames> seed=<n>
# Finetune on the task reward from a pretraining snapshot (agent=ddpg: from scratch). Every
# setting, its type, default and valid values: selfref/schema.py (FinetuneConfig); this file
# selects the config groups.
defaults:
  - finetune_schema
  - agent: ddpg
  - sr: "off"
  - override hydra/job_logging: stdout
  - _self_

hydra:
  run:
    dir: ${run_dir}
  sweep:
    dir: ${root_dir}
    subdir: finetune/${task}/${run_name:${agent.name},${sr}}/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}
  job:
    name: finetune
    chdir: false
  output_subdir: null   # the resolved config is written as <run_dir>/config.yaml
