# PPO for FlexLink-v0 from the sensors a lab rig reads (hub encoder, root strain gauge): ppo.yml (every
# setting not named below is the default config's) on the sensor observation of the nominal link, with a
# history as memory, a privileged critic (it sees the true state, the actor does not) and demonstrations
# recorded through the sensor model for the warm start.
#
#   python train.py --config agents/hyperparams/ppo_sensors.yml
#
# The policy sees [encoder_angle, root_strain, target, theta0, previous_torque, encoder_angle − target] (the
# default sensors: 8192 counts/rev, 1 µε strain noise, 16-bit ADC; no rates, no modal coordinates) for the
# last 32 control steps, and its last 32 actions. The warm start's expert (each min_cost plan tracked by its LQR
# gain) acts on the true state info["state"]; the recorded observations are the sensor observations. The
# training-only shaping reads the true state too (info["state"]); the evaluation's metrics always do.
#
# Measured (seed 0, 2 shared CPU cores). With ppo.yml's gae_lambda 0.95, lin_3e-4 and 250k critic-only steps
# (5M steps: 1052 s), PPO did not improve on the clone: the eval return was best at 250k steps, the end of the
# critic-only phase (-111.5, the clone itself), then fell to about -200 by 0.75M steps and stayed there. The same
# fall happened with the state observation and a 32-step history (-105 at 250k, -200 at 0.75M), with the
# statistics frozen and gae_lambda 0.99 alone (-151..-178 from 0.75M to 1.5M). With gae_lambda 0.99, lin_1e-4 and
# 500k critic-only steps (the settings below) it no longer collapses: eval return -111 (the clone) at 0.5M,
# -92 to -121 from 1.25M to 3M steps. The five-seed sweeps at 3M and 6M steps (192 plans) are in the README
# (Sensors); 6M is the one closer to the full-state policy's settling.
#
# Not RL Zoo-compatible as it stands: the zoo knows no PrivilegedCriticPolicy (agents.privileged).
FlexLink-v0:
  n_envs: 32                 # 32 links per vector step: 4096-step rollouts with n_steps=128
  n_timesteps: !!float 6.0e6   # the five-seed sweeps at 3M and 6M: see the top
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
    # fine_error (tanh((θ − target) / δ) appended), tried with δ = 5 mrad on five seeds before the cloning beside
    # PPO: small_down came closer to the full-state policy on four, the other manoeuvres fell behind it (10 of 30
    # within 1.15× against 19); with 20 mrad (seeds 2 and 4) nearly all fell behind (README, Sensors); not used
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
    # target and calm (tip vibration) terms; with gamma 1 an episode's shaping is Φ(end) − Φ(start). With the
    # settling-band log potential added (w_settle: 2.0, five seeds, before the cloning beside PPO) every seed was
    # ahead of lqg on every manoeuvre at reset seed 0 (over 20 noise draws: seed 3 alone), but small_down came no
    # closer to the full-state policy and 17 of 30 were within 1.15× (README, Sensors); not used
    reward_shaping: {w_progress: 50.0, w_calm: 20.0, gamma: 1.0}
    torch_threads: 1
    # behaviour cloning before PPO (agents/demonstrations.py) as in ppo.yml, the demonstrations recorded through the
    # sensors; VecNormalize's observation statistics held at the demonstrations' through PPO: with them updated,
    # the clone's eval return (actor held, the critic-only phase) fell from -108 to -146 within 250k steps.
    # 192 plans (ppo.yml: 48), solved with the objective-only Hessian (~4x faster; demonstrations, not reported
    # optima): on seed 0 the clone's eval return went from -111 (48 plans) to -70, and the run's paper-manoeuvre
    # settling from 0.390 s to 0.260 s. Then, beside PPO (bc_steps, as in ppo_payload.yml), 10 minibatches of the
    # demonstrations after each update pull the actor to the expert's actions, with a weight that fades to 0 at
    # 6M steps: without it PPO fell below the clone after the actor's release on four seeds of five, and the
    # sweep settled within 1.15x the full-state policy on 19 of 30 seed-manoeuvres at reset seed 0; with it, on 30
    # of 30 (README, Sensors)
    warm_start: {manoeuvres: 192, plan_hessian: objective, rollouts: 8, noise: 0.3, epochs: 30, critic_steps: 500000,
                 freeze_normalization: true, bc_steps: 6000000, bc_batches: 10}
    # model.zip is the best of the 24 evaluations of training (mean return over the four evaluation
    # manoeuvres; the held-out ones are not among them), the end of training last_model.zip: PPO can still
    # unlearn the clone late (in the 48-plan sweep, seed 2 fell from -68 at 0.5M steps to -197 at the end)
    final_model: best
