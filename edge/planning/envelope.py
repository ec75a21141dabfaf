"""The speed envelope: the most throttle a learned policy gets, from the mapped path ahead.

A Q-network picks steering and acceleration from its table. The envelope leaves the steering alone
and caps the acceleration so that the car does not go faster than the car's own planner would on
the same map: the speed `v_ref` that pure pursuit on the SLAM map (edge/planning/map_pursuit.py) asks for,
the least of the curvature limit of the centreline ahead (lateral budget `aggressiveness` x mu g),
the braking distance to each corner, the stop before the end of what is mapped, and the cap.
The cap on the acceleration is `speed_gain * (v_ref - speed)`, no lower than the braking limit:
below `v_ref` it only softens the approach to it, above it the car brakes.

The network is trained with the same envelope in its environment (training/env.py,
`env.speed_envelope`): it learns Q-values of actions as they are carried out. The exported model
names it in its metadata (`speed_envelope`: JSON `{"id": "map-pursuit/2", "aggressiveness": a}`)
and the car's runner (edge/policy/runner.py) applies exactly that one; a model without the key drives
without an envelope, as it was trained. Why it exists, measured: docs/training.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from edge.errors import ConeracerError
from edge.planning.map_pursuit import SHARP_TURN_RAD, STEER_SPEED_SHARE, MapPursuit, MapPursuitParams

# Each planner id is one record of MapPursuitParams features (edge/planning/map_pursuit.py). A model
# drives under the id it was trained with (metadata `speed_envelope`), or the one its metadata
# `planner` names (`coneracer export MODEL.onnx --planner ID`); its boundary/4 hint comes from that
# planner too. Only the ids an artifact needs are kept (docs/decisions/006-kept-versions.md):
# /2, the shipped model's training envelope, and /4, what the car drives.
ENVELOPES = {
    # the speed held to what the steered curvature allows (STEER_SPEED_SHARE)
    "map-pursuit/2": {"steer_speed_share": STEER_SPEED_SHARE, "boundary_edges": False, "sharp_turn_rad": 0.0},
    # and a chain that never steps across the boundary (BOUNDARY_GAP_WIDTHS) and turns square corners (SHARP_TURN_RAD)
    "map-pursuit/4": {"steer_speed_share": STEER_SPEED_SHARE, "boundary_edges": True, "sharp_turn_rad": SHARP_TURN_RAD},
}
ENVELOPE_ID = "map-pursuit/4"  # the newest: pure pursuit's, and a training env's unless its config names another
HINT_AGGRESSIVENESS = 0.35  # the planner whose suggestion the boundary/4 encoder carries (fixed by that encoding)


def planner_overrides(ident) -> dict:
    """The MapPursuitParams overrides of planner `ident` (an ENVELOPES id), or an error naming the
    ids this build has: every way a planner is named (metadata, env config, --planner) comes here."""
    try:
        return ENVELOPES[ident]
    except (KeyError, TypeError):
        raise ConeracerError(f"planner {ident!r}: this build has {', '.join(ENVELOPES)} only") from None


@dataclass(frozen=True)
class EnvelopeSpec:
    """Which speed envelope: its planner id and lateral budget (checked however it arrives)."""
    aggressiveness: float = 0.35  # the lateral budget as a share of mu g (the car's pure pursuit: 0.35)
    id: str = ENVELOPE_ID

    def __post_init__(self):  # every way in (metadata, env config, --envelope) is checked here
        try:
            planner_overrides(self.id)
        except ConeracerError as err:
            raise ConeracerError(f"speed_envelope: {err}") from None
        if not (0.0 < self.aggressiveness <= 1.0):
            raise ConeracerError(f"speed_envelope aggressiveness {self.aggressiveness}: must be in (0, 1]")

    def to_json(self) -> str:
        """The spec as the metadata stores it."""
        return json.dumps({"id": self.id, "aggressiveness": self.aggressiveness}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "EnvelopeSpec":
        """A spec from metadata JSON, or an error naming what is wrong with it."""
        try:
            d = json.loads(text)
            a, ident = float(d["aggressiveness"]), str(d["id"])
        except (ValueError, KeyError, TypeError) as e:
            raise ConeracerError(f"speed_envelope {text[:80]!r} is not valid ({e}); expected "
                                 f'{{"id": "{ENVELOPE_ID}", "aggressiveness": 0.35}}') from None
        return cls(aggressiveness=a, id=ident)


def parse_setting(value) -> "str | EnvelopeSpec | None":
    """The car's and the tools' envelope setting: `model` (the one the model's metadata names: the
    default), `off` (none), or an aggressiveness in (0, 1] (this envelope instead of the model's:
    a team at the track driving a model more carefully, or an A/B). Returns what `OnnxPolicy`
    takes: "model", None, or an `EnvelopeSpec`."""
    if value in ("model", "off"):
        return None if value == "off" else "model"
    try:
        a = float(value)
    except (TypeError, ValueError):
        a = None
    if a is None or isinstance(value, bool):
        raise ConeracerError(f"speed envelope {value!r}: use model, off or an aggressiveness in (0, 1] such as 0.35")
    try:
        return EnvelopeSpec(a)
    except ConeracerError as e:
        raise ConeracerError(f"speed envelope {value!r}: use model, off or an aggressiveness in (0, 1] such as 0.35 ({e})") from None


class SpeedEnvelope:
    """`limit(view)` -> v_ref (m/s); `cap(accel, speed, v_ref)` -> the acceleration carried out;
    `plan(view)` -> (steer_rad, v_ref): the planner's whole suggestion (boundary/4's hint)."""

    def __init__(self, profile, spec: EnvelopeSpec = EnvelopeSpec()):
        self.spec = spec
        self.planner = MapPursuit(MapPursuitParams.for_profile(profile, spec.aggressiveness, **planner_overrides(spec.id)))
        pp = self.planner.p.pursuit
        self.gain = pp.speed_gain
        self.a_min = -1.5 * pp.a_brake_mps2

    def reset(self) -> None:
        """Forget the planner's state (a new drive)."""
        self.planner = MapPursuit(self.planner.p)

    def plan(self, view) -> tuple[float, float]:
        """The planner's steering and v_ref on this view."""
        steer, _, info = self.planner.command(view.pose, view.speed_mps, view.map_xy, view.map_colour,
                                              view.map_seen, view.map_version)
        return float(steer), float(info["v_ref"])

    def limit(self, view) -> float:
        """v_ref alone: the speed the planner would drive here."""
        return self.plan(view)[1]

    def cap(self, accel: float, speed: float, v_ref: float) -> float:
        """`accel` capped at speed_gain x (v_ref - speed), never below the braking limit."""
        top = max(self.gain * (v_ref - speed), self.a_min)
        return accel if accel <= top or not math.isfinite(top) else top


def hint_planner(profile, envelope: "SpeedEnvelope | None", planner_id: str | None = None) -> SpeedEnvelope:
    """The planner that gives boundary/4 its hint: `planner_id`'s (an envelope id; default: the
    envelope's, else the current one) at the hint's budget. It is the envelope's own where that is
    the same planner (one planner call a decision serves both), otherwise one of its own."""
    planner_id = planner_id or (envelope.spec.id if envelope is not None else ENVELOPE_ID)
    spec = EnvelopeSpec(HINT_AGGRESSIVENESS, planner_id)
    if envelope is not None and envelope.spec == spec:
        return envelope
    return SpeedEnvelope(profile, spec)
