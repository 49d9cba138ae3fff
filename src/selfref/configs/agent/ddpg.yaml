# DDPG from scratch: no URL method (the expert baseline, and the "0 pretraining frames" point).
name: ddpg
