# SMM (Lee et al., 2019). Only SMM's own hyperparameters; the DDPG ones are in selfref/schema.py.
name: smm
skill_dim: 4                 # one-hot skills, one per episode
sp_lr: 1.0e-3                # skill discriminator d(z|s)
vae_lr: 1.0e-2               # density model q(s|z)
vae_beta: 0.5                # weight of the VAE's KL term
vae_hidden_dim: 150
code_dim: 128
state_ent_coef: 1.0          # · reconstruction error (≈ −log q(s|z))
latent_ent_coef: 1.0         # · log|Z|
latent_cond_ent_coef: 1.0    # · discriminator cross-entropy (URLB's sign; the paper's is −1)
