# RND (Burda et al., 2018). Only RND's own hyperparameters; the DDPG ones are in selfref/schema.py.
name: rnd
rep_dim: 512
lr: 1.0e-4
scale: 1.0
clip_val: 5.0
reward_after_update: false   # true: URLB's second forward pass (the reward from the just-updated predictor)
