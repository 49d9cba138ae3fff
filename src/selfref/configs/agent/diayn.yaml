# DIAYN (Eysenbach et al., 2018). Only DIAYN's own hyperparameters; the DDPG ones are in selfref/schema.py.
name: diayn
skill_dim: 16                # one-hot skills, uniform prior
update_skill_every_step: 50  # resample the skill every 50 steps (also in finetuning, as URLB)
diayn_scale: 1.0
lr: 1.0e-4                   # discriminator (URLB uses the backbone's lr)
reward_after_update: false   # true: URLB's second pass (the reward by the just-updated networks)
