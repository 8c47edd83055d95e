# Thesis chapter 3 settings for trainers.direct_pose (§3.3-§3.4): 224 px whole-image input, batch 8,
# 170 epochs, Adam 5e-4 halved every 40 epochs, J = 3 L_t + 10 L_r + 20 L_p + 8 exp((|q|^2 - 1)^2),
# 20 % random occluders of 10-40 px (fractions of the 224 px input, so they scale with image_size). Use: python -m synthgen.trainers.direct_pose config=direct_pose data=DIR
epochs: 170
batch_size: 8
image_size: 224
crop: full
model:
  stem: [32, 64, 128]
  growth: 32
  bottleneck: 4
  fc: 1024
  dropout: 0.2
  t_scale: 1000.0
loss:
  alpha: 3.0
  beta: 10.0
  gamma: 20.0
  lam: 8.0
  regularizer: exponential
  n_points: 4
optim:
  lr: 5.0e-4
  lr_step: 40
  lr_gamma: 0.5
augment:
  enabled: true
  occlusion_prob: 0.2
  occlusion_min_frac: 0.044642857  # 10 / 224
  occlusion_max_frac: 0.178571429  # 40 / 224
