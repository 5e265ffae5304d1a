env_id: FlexLink-v0
algo: ppo
seed: 3
hyperparams:
  n_envs: 32
  n_timesteps: 6000000.0
  policy: PrivilegedCriticPolicy
  normalize:
    norm_obs: true
    norm_reward: true
  n_steps: 128
  batch_size: 1024
  n_epochs: 10
  gamma: 0.995
  gae_lambda: 0.99
  learning_rate: lin_1e-4
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs: dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh,
    log_std_init=-2.0, critic_inputs=6)
  env_kwargs:
    observation: sensors
    move_range:
    - -0.9
    - 0.9
    damping_ratio_range:
    - 0.0
    - 0.03
    w_failure: 0.02
  env_wrapper:
  - flexlink_gym.wrappers.TorqueRateAction:
      max_torque_rate: 15.0
  - flexlink_gym.wrappers.PrecisionReward:
      w_progress: 50.0
      w_calm: 20.0
      gamma: 1.0
  - flexlink_gym.wrappers.AgentObservation:
      drop:
      - time
      angle_error: true
  - flexlink_gym.wrappers.HistoryObservation:
      k: 32
  - flexlink_gym.wrappers.CriticState: {}
  eval_freq: 250000
  checkpoint_freq: 500000
  stop_on_target: null
  reward_shaping:
    w_progress: 50.0
    w_calm: 20.0
    gamma: 1.0
  torch_threads: 1
  warm_start:
    manoeuvres: 192
    plan_hessian: objective
    rollouts: 8
    noise: 0.3
    epochs: 30
    critic_steps: 500000
    freeze_normalization: true
    bc_steps: 6000000
    bc_batches: 10
  final_model: best
  checkpoint_seconds: 60.0
env_kwargs:
  observation: sensors
  move_range:
  - -0.9
  - 0.9
  damping_ratio_range:
  - 0.0
  - 0.03
  w_failure: 0.02
