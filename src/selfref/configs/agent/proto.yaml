# ProtoRL (Yarats et al., 2021), URLB's states version. Only ProtoRL's own hyperparameters; the
# DDPG ones are in selfref/schema.py. URLB key names, except encoder_target_tau (no encoder for states:
# the EMA is the predictor's) and the Sinkhorn iteration count (hard-coded 3 in URLB).
name: proto
pred_dim: 128
proj_dim: 512
num_protos: 512
tau: 0.1
topk: 3
queue_size: 2048
predictor_target_tau: 0.05
sinkhorn_iters: 3
lr: 1.0e-4
