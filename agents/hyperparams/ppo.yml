# PPO hyperparameters for FlexLink, zoo style: one entry per env id.
FlexLink-v0:
  n_envs: 32
  n_timesteps: !!float 1.0e6
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  n_steps: 128
  batch_size: 1024
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: lin_1e-3
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch: {pi: [64, 64], vf: [64, 64]}
    activation_fn: tanh
    log_std_init: -1.0
  env_kwargs: {}
  eval_freq: 50000
  checkpoint_freq: 100000
  stop_on_target: null
  torch_threads: 1
