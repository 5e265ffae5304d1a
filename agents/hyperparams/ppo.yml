# PPO hyperparameters for FlexLink, zoo style: one entry per env id (see agents/config.py).
#
# The default run (python train.py) takes about 8-9 minutes on 2 CPU cores: the native vector
# env steps 32 links in one numba call, so PPO runs at ~15k env steps/s with a 64x64 MLP.
FlexLink-v0:
  n_envs: 32                 # 32 links per vector step: 4096-step rollouts with n_steps=128
  n_timesteps: !!float 8.0e6
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}   # obs scales span 1e-3 m .. 20 rad/s
  n_steps: 128               # rollout 128 x 32 = 4096 steps (~20 episodes of 200 steps)
  batch_size: 1024
  n_epochs: 10
  gamma: 0.995               # horizon ~200 steps = one episode: residual vibration is paid late
  gae_lambda: 0.95
  learning_rate: lin_1e-3    # annealed to 0: the end of training refines the final angle
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch: {pi: [64, 64], vf: [64, 64]}
    activation_fn: tanh
    log_std_init: -1.0       # std 0.37 of the [-1, 1] action = 18 N·m of exploration torque
  env_kwargs:
    move_range: [-0.9, 0.9]              # covers every evaluation manoeuvre (up to 0.8 rad)
    damping_ratio_range: [0.0, 0.03]     # domain randomisation of the modal damping (payload: nominal)
    w_angle: 10.0                        # reward weights (env defaults 1, 0.5, 0.05, 0.01)
    w_vib: 1.0
  eval_freq: 250000
  checkpoint_freq: 500000
  stop_on_target: null
  gravity_feedforward: true  # torque = holding torque of the nominal link at θ + 50·action
  angle_error_obs: true      # the agent also sees θ − target
  drop_obs: [time]           # a time-invariant feedback law; the time limit is bootstrapped through
  reward_shaping: null
  torch_threads: 1
