"""The action table: the discrete (steer, acceleration) grid a Q-network picks from, per profile.

Action k is `steer_frac[k // A] * steering.max_rad` and `accel_frac[k % A] * a` where a is the
profile's drive limit for positive fractions and its brake limit for negative ones. The table is
carried in the ONNX metadata (`action_table`, JSON) and the car refuses a model whose table is not
the one it would build for its profile.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

# 15 x 7 = 105 actions. Finer near the centre, where a car on a lap steers most of the time: on 12
# hard tracks the car's own pure pursuit, rounded to the table and held 50 ms, laps 10 where the
# earlier 9 x 5 table let it lap 7 (unrounded, it lapped 9 of the first 10).
STEER_FRACS = (-1.0, -0.7, -0.5, -0.35, -0.22, -0.12, -0.05, 0.0, 0.05, 0.12, 0.22, 0.35, 0.5, 0.7, 1.0)
ACCEL_FRACS = (-1.0, -0.5, -0.2, 0.0, 0.2, 0.5, 1.0)


@dataclass(frozen=True)
class ActionTable:
    """The discrete actions a Q-network picks from: (steering, acceleration) pairs for one profile."""
    steer_rad: np.ndarray  # (K,)
    accel_mps2: np.ndarray  # (K,)
    profile: str

    @classmethod
    def for_profile(cls, profile, steer_fracs=STEER_FRACS, accel_fracs=ACCEL_FRACS) -> "ActionTable":
        """The table for a profile: steering fractions of full lock by acceleration fractions of its limits."""
        a_up = 0.8 * profile.max_accel_mps2
        a_down = min(0.5 * profile.tyre.mu * 9.81, 0.8 * profile.drive.max_brake_decel_mps2)
        st, ac = [], []
        for sf in steer_fracs:
            for af in accel_fracs:
                st.append(sf * profile.steering.max_rad)
                ac.append(af * (a_up if af > 0 else a_down))
        return cls(np.round(np.array(st), 6), np.round(np.array(ac), 6), profile.name)

    def __len__(self) -> int:
        return len(self.steer_rad)

    def __getitem__(self, k: int) -> tuple[float, float]:
        return float(self.steer_rad[k]), float(self.accel_mps2[k])

    def nearest(self, steer_rad: float, accel_mps2: float, steer_max_rad: float) -> int:
        """The action closest to a continuous command: steering over `steer_max_rad` and acceleration
        over the table's largest |value|, each as a share of its range (how the pure pursuit expert's
        command becomes a demonstration, and the rounded planner's)."""
        ds = (self.steer_rad - steer_rad) / steer_max_rad
        da = (self.accel_mps2 - accel_mps2) / max(float(np.abs(self.accel_mps2).max()), 1e-6)
        return int(np.argmin(ds * ds + da * da))

    def to_json(self) -> str:
        """The table as the model's metadata stores it."""
        return json.dumps({"profile": self.profile, "steer_rad": self.steer_rad.tolist(),
                           "accel_mps2": self.accel_mps2.tolist()}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "ActionTable":
        """A table from metadata JSON."""
        d = json.loads(text)
        return cls(np.array(d["steer_rad"], float), np.array(d["accel_mps2"], float), d["profile"])

    def same_as(self, other: "ActionTable") -> bool:
        """The same actions, to 1e-6."""
        return (len(self) == len(other) and np.allclose(self.steer_rad, other.steer_rad, atol=1e-6)
                and np.allclose(self.accel_mps2, other.accel_mps2, atol=1e-6))
