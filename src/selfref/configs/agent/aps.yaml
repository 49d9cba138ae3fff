# APS (Liu & Abbeel, 2021). Only APS's own hyperparameters (URLB's aps.yaml); DDPG's are in selfref/schema.py.
name: aps
sf_dim: 10                    # successor-feature / task dimension (= skill_dim)
update_task_every_step: 5     # pretraining: a new random unit w every 5 steps
lr: 1.0e-4
knn_k: 12
knn_avg: true
knn_rms: true                 # kNN distances / their running mean (URLB's PBE)
knn_clip: 1.0e-4
reward_after_update: true     # reward on φ re-encoded after this step's update, as URLB | false: the loss's pass
num_init_steps: 4096          # finetuning: transitions after the seed frames that w is fitted on
task_solver: normal           # finetuning w: normal equations in float64 (repeatable) | lstsq (URLB: float32 lstsq, which MKL rounds differently per process)
