# PPO hyperparameters for FlexLink, in RL Zoo's format: one entry per env id (see agents/config.py).
#
#   python train.py                                                     # this harness
#   python -m rl_zoo3.train --algo ppo --env FlexLink-v0 --gym-packages flexlink_gym \
#       --conf-file agents/hyperparams/ppo.yml                          # RL Zoo, same file
#
# The default run (python train.py) trains in about 5 minutes on 2 CPU cores (the native vector env
# steps 32 links in one numba call: PPO runs at ~18k env steps/s with a 64x64 MLP), after a warm
# start that takes ~3.5 min the first time (solving its 48 plans) and ~20 s once they are cached.
FlexLink-v0:
  n_envs: 32                 # 32 links per vector step: 4096-step rollouts with n_steps=128
  n_timesteps: !!float 5.0e6
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}   # obs scales span 0.38 .. 140 (bounds); gamma follows PPO's
  n_steps: 128               # rollout 128 x 32 = 4096 steps (~20 episodes of 200 steps)
  batch_size: 1024
  n_epochs: 10
  gamma: 0.995               # horizon ~200 steps = one episode: residual vibration is paid late
  gae_lambda: 0.95
  learning_rate: lin_3e-4    # annealed to 0; from the warm start, lin_1e-3 unlearned the clone (back to holding still)
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  # log_std_init -2: std 0.135 of the [-1, 1] action = 2 N·m per step of exploration torque rate (kept
  # fixed through training: warm_start.freeze_log_std)
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh, log_std_init=-2.0)"
  env_kwargs:
    move_range: [-0.9, 0.9]              # covers every evaluation manoeuvre (up to 0.8 rad)
    damping_ratio_range: [0.0, 0.03]     # domain randomisation of the modal damping (payload: nominal)
    # a failure costs 0.02 x the worst live step (~5.7) for every step left: still far above any live
    # step of a move, but early failures no longer swamp VecNormalize's running return scale
    w_failure: 0.02
    # reward weights: the env defaults (w_band, w_guide, w_effort, w_torque_rate, w_peak, w_peak4)
  env_wrapper:               # the agent-side transforms; train.py applies their vector forms
    # the action is a torque rate: τ = τ_prev + 15·action [N·m per 5 ms step], so chatter is impossible;
    # 15 lets the expert follow every optimum of the demonstrations (10 made it fail on 1-2 large moves of 48)
    - flexlink_gym.wrappers.TorqueRateAction: {max_torque_rate: 15.0}
    # a time-invariant feedback law (the time limit is bootstrapped through) that also sees θ − target
    - flexlink_gym.wrappers.AgentObservation: {drop: [time], angle_error: true}

# Settings of train.py alone: RL Zoo reads only the env id's entry above, so it ignores these.
harness:
  FlexLink-v0:
    eval_freq: 250000          # env steps between evaluations on the fixed manoeuvres
    checkpoint_freq: 500000    # env steps between checkpoints
    stop_on_target: null       # {metric: threshold}: stop once every eval mean is at or below it
    # training-only shaping (flexlink_gym.wrappers.PrecisionReward): potential-based progress towards the
    # target and calm (tip vibration) terms; with gamma 1 an episode's shaping is Φ(end) − Φ(start)
    reward_shaping: {w_progress: 50.0, w_calm: 20.0, gamma: 1.0}
    torch_threads: 1
    # behaviour cloning before PPO (agents/demonstrations.py): 48 min_cost optima of drawn manoeuvres, each
    # tracked by its LQR gain and rolled out 8 times with action noise 0..0.3 (DART); 30 epochs; then
    # 250k PPO steps that train the value network only (without them, seeds 1 and 3 of five unlearned
    # the clone: eval returns -84 -> -175 and -140 -> -199 within 1.5M steps)
    warm_start: {manoeuvres: 48, rollouts: 8, noise: 0.3, epochs: 30, critic_steps: 250000}
    # model.zip is the best of the 20 evaluations of training (mean return over the four evaluation
    # manoeuvres; the held-out ones are not among them), the end of training last_model.zip: PPO can still
    # unlearn the clone late (seed 2 of five fell from -68 at 0.5M steps to -197 at the end)
    final_model: best
