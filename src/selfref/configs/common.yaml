# Settings shared by pretrain and finetune (the DDPG ones live here, once).
seed: 0
device: auto            # auto = cuda when available, else cpu
action_repeat: 1
num_seed_frames: 4000   # uniform random actions before the first update
root_dir: runs          # every run directory lives under it
tensorboard: true
use_wandb: false        # also log to Weights & Biases (pip install -e '.[wandb]'; WANDB_MODE=offline works)
wandb_project: selfref
# Evaluation videos, <run_dir>/eval_video/<frame>.mp4 (pip install -e '.[video]'): false, true
# (the first episode of every evaluation, URLB's save_video) or last (the final evaluation's).
save_video: false
torch_threads: 0        # intra-op threads; 0 = PyTorch's default (one per core)
# 'highest' = exact fp32 matmuls. 'medium' lets oneDNN (AMX/AVX512-BF16 CPUs) or CUDA use
# bf16 inputs with fp32 accumulation: ~1.4x faster updates here, ~1e-2 relative matmul error.
matmul_precision: highest
checkpoint_every_frames: 100000   # resumable checkpoint (at an episode boundary); 0 = never
keep_checkpoint: false            # delete it once the run has finished
replay:
  capacity: 1000000
  nstep: 3
  discount: 0.99
  # true: URLB's sampling (finished episodes only, whole n-step horizons only); false: every
  # transition, the current episode's included, horizons truncated at the episode's end.
  urlb_sampling: false
ddpg:
  hidden_dim: 256
  batch_size: 512
  lr: 1.0e-4
  critic_target_tau: 0.01
  update_every_steps: 2
  stddev_schedule: 0.2    # a number or 'linear(init,final,duration)'
  stddev_clip: 0.3
