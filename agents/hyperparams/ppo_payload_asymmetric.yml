# Ablation of ppo_payload.yml as it was when measured, with 24 exact-Hessian warm-start plans and 3M steps (it
# now has 192, 12M, cloning beside PPO and payloads to 0.8 kg):
# the same config with an asymmetric critic (CriticState appends the true state
# [θ, a, θ̇, ȧ] for the value network; PrivilegedCriticPolicy zeroes it on the actor's side; load_policy runs the
# actor from raw observations). The payload itself is not among the critic's inputs.
#
#   python -m agents.sweep --config agents/hyperparams/ppo_payload_asymmetric.yml --seeds 0 1 --out sweeps/asym \
#       --cpus-per-trial 1 --quick-eval
#
# Measured (seeds 0 and 1, python -m agents.payload_report --policy sweeps/asym/seed_S): settles at 12 and 12 of
# the 12 grid points, residual <= 1 mm at 3 and 4, ahead of lqi and adaptive_lqr at 3 and 3 (ppo_payload.yml's
# seeds 0 and 1: 11 and 12, 3 and 8, 3 and 9).
#
# Below: ppo_payload.yml's settings and comments, with policy, policy_kwargs and env_wrapper changed.
#
# PPO for FlexLink-v0 carrying a tip payload it is not told: ppo.yml (every setting not named below is the
# default config's) with the payload randomised and never observed, a history as memory, and
# payload-aware demonstrations for the warm start.
#
#   python train.py --config agents/hyperparams/ppo_payload.yml
#   python -m rl_zoo3.train --algo ppo --env FlexLink-v0 --gym-packages flexlink_gym \
#       --conf-file agents/hyperparams/ppo_payload.yml
#
# The payload never enters the observation: the policy must infer it from how the link answers its
# torques (the history) and from the static sag of the link at rest (the modal coordinates of the
# first observation).
#
# Measured (seed 0, 2 shared CPU cores): the 24 payload plans solve in 331 s cold (sequential min_cost,
# 1-48 s each) and load in 2.4 s cached (the whole warm start: 341 s cold, 16-40 s cached); PPO's 3M steps
# took 279 s. On the payload grid (python -m agents.payload_report --policy RUN, 12 points):
#
#   run (seed 0)                                   settles  final <= 2 mrad  residual <= 1 mm  ahead of lqi and adaptive_lqr
#   the clone alone (warm start, statistics kept)    9/12        0/12             5/12               5/12
#   this config, model.zip (best eval, 2.5M steps)  11/12        9/12             3/12               3/12
#   this config, last_model.zip (3M steps)          10/12        9/12             6/12               6/12
#   before (lin_3e-4, gae_lambda 0.95, critic 250k,
#     statistics updated, nominal selection):
#     model.zip (0.5M) / last_model.zip (5M)        4/12 / 1/12  3/12 / 7/12     0/12 / 0/12        0/12 / 0/12
#
# Why PPO unlearned the clone, and what each setting below does about it:
# - VecNormalize's statistics moved under the held actor (0.2 std of mean shift in 0.5M critic-only steps):
#   the clone itself went from 9 to 0 of 12 settling points. warm_start.freeze_normalization keeps them.
# - With them kept, PPO still lowered its own training return from the moment the actor was released
#   (shaped -145 -> -169 within 0.45M steps, KL 0.005 an update, explained variance 0.97): with gae_lambda
#   0.95 (an 18-step window) the advantages lean on a critic that cannot see the payload, over a link whose
#   first period is ~40 steps. gae_lambda 0.99 (a ~70-step window) is the one change between the run that
#   unlearned (0/12 at 3M) and this one (eval return, nominal / payload plants: -148.7 / -164.5 for the
#   clone, -136.3 / -143.2 at 2.5M).
# - eval_plants: model.zip is chosen over payload plants too (none of them a grid or held-out point).
FlexLink-v0:
  n_envs: 32                 # 32 links per vector step: 4096-step rollouts with n_steps=128
  n_timesteps: !!float 3.0e6   # measured at 3M (the best evaluation came at 2.5M)
  policy: PrivilegedCriticPolicy
  normalize: {norm_obs: true, norm_reward: true}   # obs scales span 0.38 .. 140 (bounds); gamma follows PPO's
  n_steps: 128               # rollout 128 x 32 = 4096 steps (~20 episodes of 200 steps)
  batch_size: 1024
  n_epochs: 10
  gamma: 0.995               # horizon ~200 steps = one episode: residual vibration is paid late
  gae_lambda: 0.99           # ~70-step advantage window: the critic does not see the payload (see the top)
  learning_rate: lin_1e-4    # annealed to 0 (ppo.yml: lin_3e-4; not measured apart from gae_lambda and critic_steps)
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  # log_std_init -2: std 0.135 of the [-1, 1] action = 2 N·m per step of exploration torque rate (kept
  # fixed through training: warm_start.freeze_log_std)
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh, log_std_init=-2.0, critic_inputs=6)"
  env_kwargs:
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
    # memory: the last 8 agent observations and actions (8·10 + 8 = 88 inputs). 8 steps = 40 ms is about a
    # quarter of the loaded link's first period (~4-6 Hz), long enough to tell the rigid acceleration that
    # the payload's inertia and weight set (θ̈ ≈ (τ − gravity torque)/J0) from the vibration riding on it,
    # short enough to keep the MLP's input small; 4 steps (15 ms of differences) mostly sees the vibration
    - flexlink_gym.wrappers.HistoryObservation: {k: 8}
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
    # payload-aware behaviour cloning: 24 drawn manoeuvres, each on the plant (payload, damping) the training
    # env draws with it, planned by that plant's own min_cost and tracked by that plant's LQR gain; 24 plans
    # (not ppo.yml's 48) so that they solve in a few minutes cold (sequential min_cost solves); the actor is held
    # for 0.5M steps while the critic fits the clone's returns; the normaliser keeps the demonstrations' statistics
    warm_start: {manoeuvres: 24, rollouts: 16, noise: 0.3, epochs: 30, critic_steps: 500000, payload_plants: true,
                 freeze_normalization: true}
    # model.zip is the best of the 12 evaluations of training by the mean return over the four evaluation
    # manoeuvres on the nominal link and on these three payload plants [payload/link mass, damping ratio]
    # (16 episodes an evaluation; the held-out manoeuvres and the report's grid and held-out plants are not
    # among them), the end of training last_model.zip
    final_model: best
    eval_plants: [[0.1, 0.02], [0.25, 0.02], [0.4, 0.02]]
