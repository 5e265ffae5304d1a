"""FlexLink-v0's default torque limit and control step: the one place every module takes them from."""

MAX_TORQUE = 50.0  # [N·m] |τ| limit of the env's action space (the paper's triangular profile peaks ~43)
CONTROL_DT = 0.005  # [s] control step: torque held over it (zero-order hold)
SIM_DT = 0.001  # [s] RK4 step of the env (5 per control step)
