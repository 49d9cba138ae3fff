# MOSS (Zhao et al., 2022). CIC's hyperparameters plus the mode logic; DDPG's are in common.yaml.
name: moss
skill_dim: 64
update_skill_every_step: 50
temperature: 0.5
lr: 1.0e-4
project_skill: true
knn_k: 16
knn_avg: true
knn_rms: true                 # standardise kNN distances by running mean and std
knn_clip: 5.0e-4
skill_search: grid            # finetuning: constant (skill 0.5, explore) | grid | random
search_size: 4                # candidates, one episode each
skill_mode: sign              # how the mode is encoded: sign (control = −skill) | half
partitions: 2.0               # the episode is cut into parts alternating explore / control
