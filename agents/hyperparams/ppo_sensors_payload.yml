# PPO for FlexLink-v0 from the sensors, carrying a tip payload it is not told: ppo_sensors.yml (hub encoder
# and root strain gauge, a 32-step history, a privileged critic that sees the true state, demonstrations
# recorded through the sensor model) with ppo_payload.yml's randomisation as it was when measured (payload
# 0-0.72 kg, m_p/m 0-0.5, damping 0-0.03, never observed), payload-aware demonstrations (each plan its plant's
# own min_cost plan, tracked by that plant's LQR gain) and best-model selection over three payload plants.
#
#   python -m agents.sweep --config agents/hyperparams/ppo_sensors_payload.yml --seeds 0 1 2 3 4 \
#       --out sweeps/sensors_payload --cpus-per-trial 1 --quick-eval
#   python -m agents.payload_report --policy sweeps/sensors_payload/seed_S [--limits]
#
# Measured (seeds 0 and 1; the other three were stopped): it fails. 0 of the 12 grid points settle (angle error
# 0.8-76 mrad, residual 1.1-13 mm), nor does the nominal paper manoeuvre (15 and 22 mrad short). The clone fits the
# demonstrations (action MSE 0.0093; ppo_sensors.yml's 0.0085) but returns -202 in closed loop on the evaluation
# manoeuvres (ppo_sensors.yml's clone: -111); PPO's 3M steps took that to -194.
# With 192 objective-Hessian plans (seed 0; the README gives the --hyperparams override) the clone settles at 6 of
# the 12 grid points (3 within 1 mm of residual) and at none of the held-out points; PPO lowered it from there.
# With those plans, the cloning beside PPO, payloads to 0.8 kg and 6M steps (seeds 0 and 1; README) 2 and 7 grid
# points settle within 2 mrad and 1 mm, and 0 and 1 within 1.5x the frontier: it still fails.
#
# Below: ppo_sensors.yml's settings and comments as they were when measured (3M steps; it now has 6M), with
# env_kwargs (the payload range), warm_start (24 plans on their plants, 16 rollouts each, as ppo_payload.yml) and
# eval_plants changed.
FlexLink-v0:
  n_envs: 32                 # 32 links per vector step: 4096-step rollouts with n_steps=128
  n_timesteps: !!float 3.0e6
  # the critic reads the true state that CriticState appends (critic_inputs = 2+2n = 6 entries); the actor's
  # features zero them (agents.privileged). Without it (MlpPolicy, no CriticState) PPO unlearned the clone within
  # 250k steps of the actor's release (seed 0: eval return -108 -> -199 at 0.5M steps, -201 at 1.25M); with
  # log_std_init -3 (at lin_3e-4 and lin_1e-4) and at lin_2e-5 too (-198 at 1.25M): its own shaped training return fell
  policy: PrivilegedCriticPolicy
  normalize: {norm_obs: true, norm_reward: true}   # obs scales span 0.38 .. 140 (bounds); gamma follows PPO's
  n_steps: 128               # rollout 128 x 32 = 4096 steps (~20 episodes of 200 steps)
  batch_size: 1024
  n_epochs: 10
  gamma: 0.995               # horizon ~200 steps = one episode: residual vibration is paid late
  # 0.99 (not ppo.yml's 0.95) with lin_1e-4 and 500k critic-only steps, as ppo_payload.yml: with 0.95 and
  # lin_3e-4, PPO unlearned the clone within 0.5M steps of the actor's release (eval return -111 -> -200)
  gae_lambda: 0.99
  learning_rate: lin_1e-4    # annealed to 0
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  # log_std_init -2: std 0.135 of the [-1, 1] action = 2 N·m per step of exploration torque rate (kept
  # fixed through training: warm_start.freeze_log_std)
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh, log_std_init=-2.0, critic_inputs=6)"
  env_kwargs:
    observation: sensors                 # encoder and root strain gauge with the default settings (flexlink_gym.sensors)
    move_range: [-0.9, 0.9]              # covers every evaluation manoeuvre (up to 0.8 rad)
    payload_mass_range: [0.0, 0.72]      # tip payload per episode [kg]: m_p/m from 0 to 0.5 (m = 1.445 kg)
    damping_ratio_range: [0.0, 0.03]     # modal damping per episode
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
    # memory: the last 32 agent observations and actions (32·6 + 32 = 224 inputs), 160 ms, 1.3 periods of the
    # first flexible mode of the free hub (8.4 Hz, 0.119 s). The sensors give no rates and one strain for two modes: the network
    # must difference the quantised encoder (0.77 mrad a count) and the strain, and tell the modes apart, over
    # time. Measured on the warm start's clone alone (before PPO, seed 0, the four evaluation manoeuvres): k = 8
    # (ppo_payload.yml's 40 ms) misses the target by up to 0.36 rad with 140 mm of residual vibration on the
    # paper manoeuvre; k = 16 returns -85..-188, k = 32 -84..-122 (settling at 0.31-0.52 s), k = 64 -123..-184
    # (the longer input fits worse in 30 epochs); the state observation's clone returns -59..-79.
    - flexlink_gym.wrappers.HistoryObservation: {k: 32}
    # the true state [θ, a, θ̇, ȧ] appended for the critic (training only: load_policy fills it with zeros)
    - flexlink_gym.wrappers.CriticState: {}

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
    # payload-aware behaviour cloning recorded through the sensors: 24 drawn manoeuvres, each on the plant the
    # training env draws with it (ppo_payload.yml's plans), 16 noisy rollouts each; actor held for 0.5M steps;
    # the normaliser keeps the demonstrations' statistics
    warm_start: {manoeuvres: 24, rollouts: 16, noise: 0.3, epochs: 30, critic_steps: 500000, payload_plants: true,
                 freeze_normalization: true}
    # model.zip: the best evaluation by the mean return over the four evaluation manoeuvres on the nominal link
    # and on these three payload plants [payload/link mass, damping ratio] (none a grid or held-out point)
    final_model: best
    eval_plants: [[0.1, 0.02], [0.25, 0.02], [0.4, 0.02]]
