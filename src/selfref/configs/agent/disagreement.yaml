# Disagreement (Pathak et al., 2019), URLB's states form. Only its own hyperparameters; the DDPG
# ones (and the hidden size its models share) are in selfref/schema.py.
name: disagreement
lr: 1.0e-4
num_models: 5
reward_after_update: false   # true: URLB's second pass (the reward by the just-updated networks)
