# CIC (Laskin et al., 2022). Only CIC's own hyperparameters (its cic.yaml and APTArgs); DDPG's are in selfref/schema.py.
name: cic
skill_dim: 64
update_skill_every_step: 50
temperature: 0.5
lr: 1.0e-4
project_skill: true
knn_k: 16
knn_avg: true
knn_rms: true
knn_clip: 5.0e-4
knn_rms_stat: var             # kNN distances / running variance, as CIC's RMS (its `moving_std`) | std | mean (URLB's PBE)
reward_after_update: true     # reward on φ re-encoded after this step's update, as CIC's code | false: the loss's pass
cpc_loss: cic                 # cic (CIC's code: −log(pos / (Σ exp − e^{1/T}))) | infonce (standard cross-entropy)
skill_search: none            # finetuning: none (fixed skill 0.5, CIC's code) | grid (one episode per candidate)
search_size: 4                # grid candidates (4 × 1000-step episodes = the 4000 seed frames)
