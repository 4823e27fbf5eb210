# PPO with the adaptive KL penalty (TorchRL's KLPENPPOLoss), Schulman et al. 2017 settings
name: ppo_penalty
loss: kl_penalty
clip_epsilon: 0.2   # unused by the loss; kept for the logged PPO reference range
dtarg: 0.01
beta: 1.0
entropy_coeff: 0.0
