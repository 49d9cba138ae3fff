# @package _global_
# Model-capacity ablation (section 6 and appendix, hidden 256 vs 1024; docs/sweeps.md): the ten
# baselines (no SR) with hidden_dim 1024, 3 domains x 8 seeds = 240 runs of 2M frames; the 256
# side is main_pretrain's. Run names do not carry ddpg.hidden_dim, so these runs are filed under
# <root_dir>/hidden<dim>/ to keep them apart from the main grid's.
snapshots: [50000, 100000, 500000, 1000000, 2000000]
run_dir: ${root_dir}/hidden${ddpg.hidden_dim}/pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}

hydra:
  sweep:
    subdir: hidden${ddpg.hidden_dim}/pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}
  sweeper:
    params:
      agent: aps,apt,cic,diayn,disagreement,icm,moss,proto,rnd,smm
      sr: "off"
      ddpg.hidden_dim: 1024
      domain: walker,quadruped,jaco
      seed: 0,1,2,3,4,5,6,7
