# PPO with the adaptive KL penalty (TorchRL's KLPENPPOLoss), Schulman et al. 2017 settings
defaults:
  - schema_kl_penalty  # the schema (experiments/schema.py) this file fills
  - _self_
name: ppo_penalty
loss: kl_penalty
clip_epsilon: 0.2   # unused by the loss; kept for the logged PPO reference range
dtarg: 0.01
beta: 1.0
# iteration: beta halved or doubled once per iteration from the update's mean KL (Schulman
# et al. 2017; the authors' ppo2.py:647-652). minibatch: after every minibatch, as TorchRL's
# KLPENPPOLoss does, where beta can underflow to 0 and stay there (Reacher-v5)
beta_update: iteration
entropy_coeff: 0.0
