# CIC (Laskin et al., 2022). Only CIC's own hyperparameters (its cic.yaml); DDPG's are in common.yaml.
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
skill_search: none            # finetuning: none (fixed skill 0.5) | grid (one episode per candidate)
search_size: 4                # grid candidates (4 × 1000-step episodes = the 4000 seed frames)
