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
# What carries it is the number of payload-aware plans. Measured on the payload grid (python -m
# agents.payload_report --policy RUN, 12 points; 3M steps unless said), 2 shared CPU cores:
#
#   warm-start plans (seed)               clone's eval return,        settles  final    residual  ahead of lqi and
#                                         nominal / payload plants             <= 2 mrad <= 1 mm   adaptive_lqr
#   24, exact Hessian (seed 0)            -149 / -164                 11       9        3         3
#   24, exact Hessian, 6M steps (seed 0)  -149 / -164                 12       12       6         9
#   96, objective Hessian (seeds 0, 1)    -141 / -121, -94 / -102     12, 12   12, 12   9, 9      12, 10
#   192, objective Hessian (seed 0)       -84 / -101                  12       12       10        12
#
# Then the length: the five-seed sweeps at 3M, 6M, 9M and 12M steps (all in the README, Training: an unknown
# payload) favour each longer run on most counts, though not on every seed; at 12M every seed meets the settling,
# 2 mrad and 1 mm targets and is ahead of lqi and adaptive_lqr at all 12 grid points, and its best model comes at
# 10-12M steps. The 192 plans and the fit took 218 s cold over both cores on an Intel Xeon (76-90 s with the plans
# cached), 320 s on an AMD EPYC; PPO's 12M steps 869-993 s two at a time on the first, 1624 s beside two others
# on the second.
#
# Last, two changes, each tried on five seeds at 12M steps (README): cloning beside PPO (warm_start.bc_steps) and
# payloads drawn up to 0.8 kg. Together, summed over the five seeds on the AMD EPYC: 50 grid points within 1.5x the
# frontier (40 before), 57 within 1.3x the optimum's cost (49), 25 held-out points within 1 mm (24), 59 grid points
# within 1 mm (60), and the nominal link at 1.34-1.47x the frontier (1.43-1.60x).
#
# The settings below were chosen with 24 plans:
#
# Why PPO unlearned the clone, and what each setting below does about it:
# - VecNormalize's statistics moved under the held actor (0.2 std of mean shift in 0.5M critic-only steps):
#   the clone itself went from 9 to 0 of 12 settling points. warm_start.freeze_normalization keeps them.
# - With them kept, PPO still lowered its own training return from the moment the actor was released
#   (shaped -145 -> -169 within 0.45M steps, KL 0.005 an update, explained variance 0.97): with gae_lambda
#   0.95 (an 18-step window) the advantages lean on a critic that cannot see the payload, over a link whose
#   first period is ~40 steps. gae_lambda 0.99 (a ~70-step window) is the one change between the run that
#   unlearned (0/12 at 3M) and the 24-plan run above (eval return, nominal / payload plants: -148.7 / -164.5
#   for the clone, -136.3 / -143.2 at 2.5M).
# - eval_plants: model.zip is chosen over payload plants too (none of them a grid or held-out point).
FlexLink-v0:
  n_envs: 32                 # 32 links per vector step: 4096-step rollouts with n_steps=128
  n_timesteps: !!float 12.0e6  # the five-seed sweeps at 3M, 6M, 9M and 12M: see the top
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}   # obs scales span 0.38 .. 140 (bounds); gamma follows PPO's
  n_steps: 128               # rollout 128 x 32 = 4096 steps (~20 episodes of 200 steps)
  batch_size: 1024           # 512 (seeds 0, 3) gained a frontier and a cost point on each: not yet a sweep (README)
  n_epochs: 10               # 5 (seeds 0, 3) lost frontier, cost and residual points (README)
  gamma: 0.995               # horizon ~200 steps = one episode; 0.998 (seeds 0, 3) settled the nominal link later
  gae_lambda: 0.99           # ~70-step advantage window: the critic does not see the payload (see the top)
  learning_rate: lin_1e-4    # annealed to 0 (ppo.yml: lin_3e-4); lin_2e-4 lost on four seeds (README, Training PPO)
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  # log_std_init -2: std 0.135 of the [-1, 1] action = 2 N·m per step of exploration torque rate (kept
  # fixed through training: warm_start.freeze_log_std); -2.5, -3 and -1.5 (seeds 0, 3) settled no sooner (README)
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh, log_std_init=-2.0)"
  env_kwargs:
    move_range: [-0.9, 0.9]              # covers every evaluation manoeuvre (up to 0.8 rad)
    # tip payload per episode [kg]: m_p/m from 0 to 0.55 (m = 1.445 kg), just past the held-out points' 0.5
    # (0.7225 kg); against [0, 0.72] more grid points within the frontier and cost targets; [0, 1.0] settles the
    # held-out points better and the grid's frontier and cost worse; [0, 0.9] (seeds 0, 3) gains on neither and
    # settles the nominal link later (README, "An unknown payload: a learned controller")
    payload_mass_range: [0.0, 0.8]
    # uniform: payload_low_fraction 0.25 (a quarter of the episodes payload-free) lost on two seeds (README)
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

# Settings of train.py alone: RL Zoo reads only the env id's entry above, so it ignores these.
harness:
  FlexLink-v0:
    eval_freq: 250000          # env steps between evaluations on the fixed manoeuvres
    checkpoint_freq: 500000    # env steps between checkpoints
    stop_on_target: null       # {metric: threshold}: stop once every eval mean is at or below it
    # training-only shaping (flexlink_gym.wrappers.PrecisionReward): potential-based progress towards the
    # target and calm (tip vibration) terms; with gamma 1 an episode's shaping is Φ(end) − Φ(start)
    # w_progress 100 (seeds 0, 3) met no missed target on either seed (README)
    reward_shaping: {w_progress: 50.0, w_calm: 20.0, gamma: 1.0}
    torch_threads: 1
    # payload-aware behaviour cloning: 192 drawn manoeuvres, each on the plant (payload, damping) the training
    # env draws with it, planned by that plant's own min_cost and tracked by that plant's LQR gain. The
    # manoeuvre x payload x damping space needs many plans: on seed 0 the clone alone returned -149 / -164
    # (nominal / payload eval plants) from 24 plans, -141 / -121 from 96 and -84 / -101 from 192. The plans
    # are solved with the objective-only Hessian (plan_hessian: objective, ~4x faster than the exact one;
    # they are demonstrations, not the reported optima): 192 plans and the fit took 218 s cold over both
    # cores. The actor is held for 0.5M steps while the critic fits the clone's returns; the normaliser
    # keeps the demonstrations' statistics. Then, beside PPO, 10 minibatches of the demonstrations after each update
    # pull the actor to the expert's actions, with a weight that fades to 0 at 12M steps (bc_steps): PPO otherwise
    # unlearns the clone's speed on the nominal link (README); 20 minibatches settled it later (seeds 0 and 1).
    # epochs 60 (five seeds) gained held-out points and lost frontier points (README)
    warm_start: {manoeuvres: 192, plan_hessian: objective, rollouts: 16, noise: 0.3, epochs: 30,
                 critic_steps: 500000, payload_plants: true, freeze_normalization: true,
                 bc_steps: 12000000, bc_batches: 10}
    # model.zip is the best of the 48 evaluations of training by the mean return over the four evaluation
    # manoeuvres on the nominal link and on these three payload plants [payload/link mass, damping ratio]
    # (16 episodes an evaluation; the held-out manoeuvres and the report's grid and held-out plants are not
    # among them), the end of training last_model.zip
    final_model: best
    eval_plants: [[0.1, 0.02], [0.25, 0.02], [0.4, 0.02]]
