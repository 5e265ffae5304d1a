"""Named rest-to-rest manoeuvres used by the studies, the baselines and the evaluation."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Manoeuvre:
    """Rest-to-rest move of the hub angle θ0 → θf [rad] in `duration` [s], observed for `horizon` [s]."""

    theta0: float
    target: float
    duration: float
    horizon: float = 1.0  # episode length [s]
    residual_window: float = 0.5  # residual vibration is measured over the last 0.5 s [s]

    @property
    def move(self) -> float:
        return self.target - self.theta0


#: The paper's manoeuvre: θ 0 → 0.5 rad in T = 0.2 s, on the Table-1 link with the default LinkParams.
PAPER_MANOEUVRE = Manoeuvre(theta0=0.0, target=0.5, duration=0.2)

#: Further manoeuvres of the evaluation: both directions, other amplitudes and a slower move.
EVALUATION_MANOEUVRES = {
    "paper_manoeuvre": PAPER_MANOEUVRE,
    "reverse": Manoeuvre(theta0=0.5, target=0.0, duration=0.2),
    "small_down": Manoeuvre(theta0=0.0, target=-0.25, duration=0.2),
    "large_up": Manoeuvre(theta0=-0.3, target=0.5, duration=0.3),
}

#: Manoeuvres outside training: neither its evaluations nor its demonstrations (a random draw) name
#: them. The evaluation's check of start and target angles a policy was not tuned on, one each way.
HELDOUT_MANOEUVRES = {
    "heldout_up": Manoeuvre(theta0=-0.42, target=0.17, duration=0.2),
    "heldout_down": Manoeuvre(theta0=0.38, target=-0.36, duration=0.25),
}
