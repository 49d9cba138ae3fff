# ICM (Pathak et al., 2017), URLB's states form. Only ICM's own hyperparameters; the DDPG ones
# (and the hidden size its models share) are in selfref/schema.py.
name: icm
lr: 1.0e-4
icm_scale: 1.0
reward_after_update: false   # true: URLB's second pass (the reward by the just-updated networks)
