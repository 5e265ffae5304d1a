env_id: FlexLink-v0
algo: ppo
seed: 0
hyperparams:
  n_envs: 32
  n_timesteps: 8000000.0
  policy: MlpPolicy
  normalize:
    norm_obs: true
    norm_reward: true
  n_steps: 128
  batch_size: 1024
  n_epochs: 10
  gamma: 0.995
  gae_lambda: 0.95
  learning_rate: lin_1e-3
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch:
      pi:
      - 64
      - 64
      vf:
      - 64
      - 64
    activation_fn: tanh
    log_std_init: -1.0
  env_kwargs:
    move_range:
    - -0.9
    - 0.9
    damping_ratio_range:
    - 0.0
    - 0.03
    w_angle: 10.0
    w_vib: 1.0
  eval_freq: 250000
  checkpoint_freq: 500000
  stop_on_target: null
  gravity_feedforward: true
  angle_error_obs: true
  drop_obs:
  - time
  reward_shaping: null
  torch_threads: 1
env_kwargs:
  move_range:
  - -0.9
  - 0.9
  damping_ratio_range:
  - 0.0
  - 0.03
  w_angle: 10.0
  w_vib: 1.0
