# MOSS (Zhao et al., 2022). CIC's hyperparameters plus the mode logic; DDPG's are in selfref/schema.py.
name: moss
skill_dim: 64                 # MOSS's README runs (its conf default: 32)
update_skill_every_step: 50
temperature: 0.5
lr: 1.0e-4
project_skill: true
knn_k: 16
knn_avg: true
knn_rms: true
knn_clip: 5.0e-4
knn_rms_stat: var             # standardise by the running variance (MOSS's `std`) | std | mean
minus_mean: true              # (d − running mean) / statistic, as MOSS's `minus_mean`
knn_source: obs               # kNN from φ(s) to the batch's φ(s′), as MOSS's code | next_obs (CIC: φ(s′) to φ(s′))
reward_after_update: false    # reward with the pre-update state net, as MOSS's code | true (CIC's code)
cpc_loss: cic                 # cic (CIC's and MOSS's code form) | infonce
skill_search: constant        # finetuning: constant (0.5·1, MOSS's README runs) | grid | random
search_size: 4                # grid/random candidates, one episode each
skill_mode: sign              # how the mode is encoded: sign (control = −skill, README runs) | half
partitions: 2.0               # the episode is cut into parts alternating explore / control
