# APT (Liu & Abbeel, 2021), URLB's states form. Only APT's own hyperparameters; the DDPG ones (and
# the hidden size its ICM models share) are in selfref/schema.py.
name: apt
representation: icm  # icm: learned φ (URLB's icm_apt); state: the raw state (URLB's ind_apt)
rep_dim: 512
lr: 1.0e-4
knn_k: 12
knn_avg: true
knn_clip: 0.0
knn_rms: false      # URLB icm_apt: no running-mean division
