# selfref pretrain agent=<method> domain=<domain> seed=<n>
# Reward-free pretraining on the domain's primal task; snapshots at the listed frames.
defaults:
  - common
  - agent: rnd
  - sr: "off"
  - override hydra/job_logging: stdout
  - _self_

phase: pretrain
domain: walker
num_train_frames: 2000010
snapshots: [100000, 500000, 1000000, 2000000]
run_dir: ${root_dir}/pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}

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
