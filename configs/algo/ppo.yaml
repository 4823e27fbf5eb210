name: ppo
loss: ppo
clip_epsilon: 0.2
entropy_coeff: 0.0
