# Hyperparameter search space for `python -m agents.sweep --search optuna --trials K`.
#
# objective: the evaluation metric to optimise, named <manoeuvre>/<metric> as the trials report it
#   (the PPO controller's value in the run's evaluation/evaluation.json, e.g.
#   paper_manoeuvre/final_angle_error, paper_manoeuvre/residual_tip_amplitude, paper_manoeuvre/return),
#   and whether to minimise or maximise it. A metric that is null (settling_time never reached)
#   counts as the worst value.
# space: one entry per hyperparameter (a key of agents/hyperparams/ppo.yml), each with exactly one of
#   uniform: [low, high]      loguniform: [low, high]      randint: [low, high]  (high excluded)
#   choice: [v1, v2, ...]     (values may be lists or mappings, e.g. net_arch variants)
#   and optionally format: "lin_{}" to turn the sampled number into a string (lin_X: X annealed to 0).
# The sampled values override the config and any --hyperparams given on the command line.
objective:
  metric: paper_manoeuvre/final_angle_error
  mode: min
space:
  learning_rate: {loguniform: [1.0e-4, 3.0e-3], format: "lin_{}"}
  n_epochs: {choice: [5, 10, 20]}
  gae_lambda: {uniform: [0.9, 0.99]}
  clip_range: {choice: [0.1, 0.2, 0.3]}
  ent_coef: {choice: [0.0, 0.001, 0.01]}
