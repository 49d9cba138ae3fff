# selfref pretrain agent=<method> domain=<domain> seed=<n>
# Reward-free pretraining on the domain's primal task. Every setting, its type, default and
# valid values: selfref/schema.py (PretrainConfig); this file selects the config groups.
defaults:
  - pretrain_schema
  - agent: rnd
  - sr: "off"
  - override hydra/job_logging: stdout
  - _self_

hydra:
  run:
    dir: ${run_dir}
  sweep:
    dir: ${root_dir}
    subdir: pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}
  job:
    name: pretrain
    chdir: false
  output_subdir: null   # the resolved config is written as <run_dir>/config.yaml
