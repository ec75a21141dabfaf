"""The training environment: one car on a generated track, in gymnasium's API.

The world is the HIL's (hil/world.py: the same vehicle model, wheel sensors and race control); the
observation encoder and the action table are the car's own (edge/policy/encoder.py, edge/policy/actions.py), so
a model trained here is fed exactly what the car feeds it. For speed the map is an oracle: the true
cones the stereo rig could see (the rig's own projection, range and field of view) within the last
`recent_s`, each displaced by a fixed per-episode error and seen through a noisy pose, which is the
shape of the error a SLAM map has. Evaluation (training/evaluate.py) always runs the car's own SLAM.

Each step holds one action of the table for `decision_period_s` (several world steps): the steering
target, and the acceleration turned into drive torque or brake (with the car's speed cap), through
the world's vehicle model at its own integrator sub-step; race control then accounts the step. Reset draws a new track from the generator (`tracks`), from seeds that evaluation never
uses (training seeds start at TRAIN_SEED_BASE).

Rewards (`reward`):
- `progress` (default): progress along the centreline in full-scale metres per step, minus
  `off_track_penalty` (and the episode ends) when any wheel leaves the track or the car makes no
  progress for `stall_s`, minus `cone_penalty` per cone hit, minus a small cost per step.
- `checkpoint` (the seed report's): (N - i) / dt for each checkpoint claimed, i the number already
  claimed, N their count, dt the time since the last claim; -100 and the end when the car leaves
  the track.
Either is multiplied by `reward_scale` (0.1 by default, 1 in the seed-report config).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import gymnasium as gym
import numpy as np

from edge.errors import ConeracerError
from edge.planning.envelope import ENVELOPE_ID, EnvelopeSpec, SpeedEnvelope, hint_planner, planner_overrides
from edge.planning.polyline import to_car_frame
from edge.policy.actions import ActionTable
from edge.policy.encoder import make_encoder
from edge.policy.runner import PolicyView, PurePursuitPolicy
from edge.profile import load_profile
from edge.sensors.detections import COLOUR_CODE
from hil.generate import GenerationError, generate
from hil.sensors import StereoRig
from hil.track import Track, TrackError
from hil.vehicle import Command
from hil.world import World
from training.evaluate import TRAIN_SEED_BASE  # evaluation's generated tracks use seeds below it

ENV_ID = "coneracer/ConeRacer-v0"
BLUE, YELLOW = COLOUR_CODE["blue"], COLOUR_CODE["yellow"]
_TRACKS: dict = {}  # (generator, seed, scale) -> Track with its geometry built, or None (refused)


@dataclass
class EnvConfig:
    """The env's settings (`[env]` of a training config)."""
    profile: str = "rc-1-10"
    encoder: str = "boundary"
    reward: str = "progress"  # progress | checkpoint
    tracks: str = "hard"  # hard | tight | seed | seed-simple | mixed | circle, or several joined by "+"
    track_pool: int = 2000  # draw from this many training seeds (each built once per process)
    decision_period_s: float = 0.05
    max_episode_s: float = 60.0
    laps: int = 1
    recent_s: float = 3.0
    map_noise_m: float = 0.06  # full-scale metres, per cone per episode
    pose_noise_m: float = 0.03  # full-scale metres, per step
    pose_noise_rad: float = 0.01
    off_track_penalty: float = 20.0
    cone_penalty: float = 2.0
    step_cost: float = 0.01
    reward_scale: float = 0.1  # every reward times this (Q-values near 1, which float32 parity needs)
    stall_s: float = 4.0
    start_speed_frac: float = 0.0  # start rolling at up to this fraction of the speed cap
    random_start: bool = True  # start anywhere on the lap (not only the start line)
    # the car's speed envelope (edge/planning/envelope.py), applied to every action as the car will: the
    # lateral budget's share of mu g (0.35: the car's pure pursuit), 0 for none
    speed_envelope: float = 0.0
    # which planner's envelope (and boundary/4 hint): an id of edge/planning/envelope.py ENVELOPES
    speed_envelope_id: str = ENVELOPE_ID
    # SLAM-like map errors (all off by default; full-scale metres): a pose error that drifts
    # (an Ornstein-Uhlenbeck process with this stationary std and time constant; each cone enters
    # the map through the pose of its first sighting, so the map is consistent with the pose
    # locally and off where the car comes back), cones the map never gets, false landmarks near
    # the track, and cones mapped with the wrong colour
    drift_m: float = 0.0
    drift_rad: float = 0.0
    drift_tau_s: float = 5.0
    miss_prob: float = 0.0  # per cone per episode
    false_per_100m: float = 0.0  # false landmarks per 100 m of lap
    colour_flip: float = 0.0  # per cone per episode: the other side's colour

    @classmethod
    def from_dict(cls, d: dict) -> "EnvConfig":
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ConeracerError(f"env config: unknown keys {bad}; known: {sorted(known)}")
        try:
            planner_overrides(d.get("speed_envelope_id", ENVELOPE_ID))
        except ConeracerError as e:
            raise ConeracerError(f"env config: speed_envelope_id: {e}") from None
        return cls(**d)

    def as_dict(self) -> dict:
        return asdict(self)


def circle_track(radius_m: float = 20.0, width_m: float = 5.0, spacing_m: float = 3.0) -> Track:
    """A wide circle, anticlockwise (blue inside): the tiny task the learner's CI test uses."""
    def ring(r):
        n = max(int(2 * np.pi * r / spacing_m), 12)
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        return np.column_stack([r * np.cos(a), r * np.sin(a)])
    blue, yellow = ring(radius_m - width_m / 2), ring(radius_m + width_m / 2)
    orange = np.array([[radius_m - width_m / 2 - 0.3, 0.0], [radius_m + width_m / 2 + 0.3, 0.0]])
    a0 = -6.0 / radius_m  # a few metres before the line
    return Track("circle", blue, yellow, orange,
                 start_pose=np.array([radius_m * np.cos(a0), radius_m * np.sin(a0), a0 + np.pi / 2]))


class ConeRacerEnv(gym.Env):
    """The gymnasium env: the HIL world, the car's SLAM, encoder and action table, one decision a step."""
    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | dict | None = None, track: Track | None = None, **kw):
        base = config.as_dict() if isinstance(config, EnvConfig) else (config or {})
        cfg = EnvConfig.from_dict({**base, **kw})
        if cfg.drift_tau_s <= 0:
            raise ConeracerError(f"env drift_tau_s {cfg.drift_tau_s!r}: must be > 0 (seconds)")
        if cfg.reward not in ("progress", "checkpoint"):
            raise ConeracerError(f"env reward {cfg.reward!r}: use progress or checkpoint")
        self.cfg = cfg
        self.profile = load_profile(cfg.profile)
        self.scale = self.profile.track.scale
        self.encoder = make_encoder(cfg.encoder, self.profile)
        self.table = ActionTable.for_profile(self.profile)
        self.fixed_track = track
        self.observation_space = gym.spaces.Box(-5.0, 5.0, self.encoder.shape, np.float32) if cfg.encoder.startswith("boundary") \
            else gym.spaces.Box(0.0, 3.0, self.encoder.shape, np.float32)
        self.action_space = gym.spaces.Discrete(len(self.table))
        self.n_sub = max(int(round(cfg.decision_period_s / self.profile.sim.dt_s)), 1)
        self.period = self.n_sub * self.profile.sim.dt_s
        self.speed_cap = 0.8 * self.profile.max_speed_mps  # the supervisor's cap
        self.world: World | None = None
        self.expert = PurePursuitPolicy(self.profile, planner=cfg.speed_envelope_id)  # demonstrations
        self.envelope = SpeedEnvelope(self.profile, EnvelopeSpec(cfg.speed_envelope, cfg.speed_envelope_id)) \
            if cfg.speed_envelope != 0 else None
        self.hinter = hint_planner(self.profile, self.envelope, cfg.speed_envelope_id) if self.encoder.needs_hint else None
        self._last_plan = None
        # the drifting pose error: stationary std, per-step decay and innovation std (None: no drift)
        self._drift_a = float(np.exp(-self.period / cfg.drift_tau_s))
        self._drift_std = self._drift_sd = None
        if cfg.drift_m > 0 or cfg.drift_rad > 0:
            self._drift_std = np.array([cfg.drift_m * self.scale, cfg.drift_m * self.scale, cfg.drift_rad])
            self._drift_sd = self._drift_std * np.sqrt(1.0 - self._drift_a ** 2)

    # -- episode set-up ---------------------------------------------------------------------
    def _draw_track(self) -> Track:
        if self.fixed_track is not None:
            return self.fixed_track
        kind = self.cfg.tracks
        if kind == "circle":
            return circle_track().scaled(self.scale)
        if kind == "mixed":
            kind = "hard+seed"
        if "+" in kind:
            kinds = kind.split("+")
            kind = kinds[int(self.np_random.integers(len(kinds)))]
        for _ in range(20):
            seed = TRAIN_SEED_BASE + int(self.np_random.integers(0, self.cfg.track_pool))
            key = (kind, seed, self.scale)
            if key not in _TRACKS:
                try:
                    t = generate(kind, seed).scaled(self.scale)
                    t.geometry()
                except (GenerationError, TrackError):  # a rare generator draw the track checks refuse
                    t = None
                _TRACKS[key] = t
            if _TRACKS[key] is not None:
                return _TRACKS[key]
        raise ConeracerError(f"the {kind} generator gave no track in 20 seeds")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        track = (options or {}).get("track") or self._draw_track()
        self.track = track
        wseed = int(self.np_random.integers(0, 2**31 - 1))
        self.world = World(track, self.profile, laps=self.cfg.laps, seed=wseed, stereo=False,
                           max_time_s=self.cfg.max_episode_s)
        self.world.race.stall_s = self.cfg.stall_s
        g = self.world.geometry
        if self.cfg.random_start and self.fixed_track is None and (options or {}).get("track") is None:
            i = int(self.np_random.integers(len(g.centreline)))
            x, y = g.centreline[i]
            yaw = g.heading[i] + float(self.np_random.normal(0.0, 0.05))
            st = self.world.state
            st.x[:], st.y[:], st.yaw[:] = x, y, yaw
            st.vx[:] = float(self.np_random.uniform(0.0, self.cfg.start_speed_frac)) * self.speed_cap
            self.world.race.reset(st.x, st.y)
            rr = self.world.race.race  # a lap counts from wherever it started
            rr.progress[:] = 0.0
            rr.best_progress[:] = 0.0
            rr.timing[:] = True
        self.rig = StereoRig(self.profile, self.world.rng)
        self._map_errors()
        self.last_seen = np.full(len(self.cones), -1e9)
        self.seen = np.zeros(len(self.cones), np.int32)
        self.expert.reset()
        if self.envelope is not None:
            self.envelope.reset()
        if self.hinter is not None and self.hinter is not self.envelope:
            self.hinter.reset()
        self.steer_cmd = 0.0
        self.t = 0.0
        self.n_checkpoints = self.world.race.claimed.shape[1]
        self.last_claim_t = 0.0
        self._observe_cones()
        return self._obs(), {"track": track.name}

    def _map_errors(self) -> None:
        """The cones as this episode's map will hold them: each with a fixed error, some missing,
        some with the wrong colour, and false landmarks beside the track."""
        cfg, rng, s = self.cfg, self.np_random, self.scale
        cones, colour = self.world.cones, self.world.cone_colour.copy()
        # (each draw only where its option is on: the default episode's random stream is unchanged)
        if cfg.colour_flip > 0:
            flip = (rng.uniform(size=len(cones)) < cfg.colour_flip) & np.isin(colour, (BLUE, YELLOW))
            colour[flip] = np.where(colour[flip] == BLUE, YELLOW, BLUE)
        if cfg.miss_prob > 0:
            keep = rng.uniform(size=len(cones)) >= cfg.miss_prob
            cones, colour = cones[keep], colour[keep]
        n_false = int(rng.poisson(cfg.false_per_100m * self.world.geometry.length_m / (100.0 * s))) if cfg.false_per_100m > 0 else 0
        if n_false and len(cones):
            base = cones[rng.integers(len(cones), size=n_false)]
            fake = base + rng.normal(0.0, 1.5 * s, (n_false, 2))
            cones = np.vstack([cones, fake])
            colour = np.concatenate([colour, rng.choice(np.array([BLUE, YELLOW], colour.dtype), n_false)])
        self.cones, self.colour = cones, colour
        self.mapped = cones + rng.normal(0.0, cfg.map_noise_m * s, cones.shape)
        self.drift = np.zeros(3)
        if self._drift_std is not None:  # start from the stationary distribution
            self.drift = rng.normal(0.0, self._drift_std)

    def _step_drift(self) -> None:
        if self._drift_sd is None:
            return
        self.drift = self._drift_a * self.drift + self.np_random.normal(0.0, 1.0, 3) * self._drift_sd

    # -- sensing ----------------------------------------------------------------------------
    def _observe_cones(self) -> None:
        pose = self.world.state.pose()[0]
        local = to_car_frame(pose, self.cones)
        near = np.flatnonzero((np.hypot(local[:, 0], local[:, 1]) < self.profile.sensors.max_range_m) & (local[:, 0] > 0))
        if len(near):
            pts = np.column_stack([local[near], np.zeros(len(near))])
            ok = self.rig._in_view(*self.rig._project(pts))
            vis = near[ok]
            new = vis[self.seen[vis] == 0]
            if len(new) and self.drift.any():
                # a cone enters the map through the pose estimate of the moment it is first seen:
                # consistent with the pose while the drift lasts, off once it has moved on (a
                # part of the track seen again later, the next lap)
                dx, dy, dth = self.drift
                rel = self.cones[new] - pose[:2]
                self.mapped[new] += np.column_stack([dx - dth * rel[:, 1], dy + dth * rel[:, 0]])
            self.last_seen[vis] = self.t
            self.seen[vis] += 1

    def _view(self) -> PolicyView:
        st = self.world.state
        rng = self.np_random
        noise = np.array([*rng.normal(0.0, self.cfg.pose_noise_m * self.scale, 2), rng.normal(0.0, self.cfg.pose_noise_rad)])
        pose = st.pose()[0] + noise + self.drift
        keep = self.last_seen >= self.t - self.cfg.recent_s
        return PolicyView(pose, self.mapped[keep], self.colour[keep], self.seen[keep],
                          float(st.vx[0]), float(st.r[0]), float(st.steer[0]), None)

    def _obs(self) -> np.ndarray:
        v = self._view()
        self._last_view = v
        self._last_plan = self.hinter.plan(v) if self.hinter is not None else None
        return self.encoder.encode(v.pose, v.map_xy, v.map_colour, v.map_seen, v.speed_mps, v.yaw_rate_radps, v.steer_rad,
                                   self._last_plan)

    def expert_action(self) -> int:
        """The car's pure pursuit on the same (noisy) view, as the nearest action of the table."""
        d = self.expert.decide(self._last_view)
        return self.nearest_action(d.steer_rad, d.accel_mps2)

    def nearest_action(self, steer_rad: float, accel_mps2: float) -> int:
        return self.table.nearest(steer_rad, accel_mps2, self.profile.steering.max_rad)

    # -- stepping ---------------------------------------------------------------------------
    def step(self, action):
        if self.world is None:
            raise ConeracerError("step() before reset()")
        steer, accel = self.table[int(action)]
        w = self.world
        r = w.race.race
        p0 = float(r.progress[0])
        reward = 0.0
        speed = float(w.state.vx[0])
        if self.envelope is not None:  # as the car's runner does: on the view the action was chosen from
            v_ref = self._last_plan[1] if self.envelope is self.hinter else self.envelope.limit(self._last_view)
            accel = self.envelope.cap(accel, speed, v_ref)
        torque, brake = w.vehicle.accel_to_command(np.array([accel]), np.array([speed]))
        if speed > self.speed_cap:
            torque = torque * 0.0
        # one call of the world's vehicle model over the whole decision period (same integrator
        # sub-step as the HIL's), then race control once: the HIL's physics at a tenth of the cost
        w.vehicle.step(w.state, Command(steer_rad=np.array([steer]), torque_nm=torque, brake=brake,
                                        ebs=np.array([False])), dt=self.period)
        w.steps += self.n_sub
        w.t = self.t = w.steps * w.dt
        ev = w.race.update(w.t, w.state)
        hits = int(ev["cone_hits"][0])
        cps = int(ev["checkpoints"][0].sum())
        if cps and self.cfg.reward == "checkpoint":
            before = int(w.race.claimed[0].sum()) - cps
            dt = max(w.t - self.last_claim_t, self.period)  # the seed's delta t: time since the last claim
            reward += sum(self.n_checkpoints - (before + j) for j in range(cps)) / dt
            self.last_claim_t = w.t
        lap = bool(ev["lap_done"][0])
        off = bool(r.off[0])
        self._observe_cones()
        self._step_drift()
        progress = (float(r.progress[0]) - p0) / self.scale
        if self.cfg.reward == "progress":
            reward += progress - self.cfg.cone_penalty * hits - self.cfg.step_cost
            if off:
                reward -= self.cfg.off_track_penalty
        elif off:
            reward -= 100.0
        reward *= self.cfg.reward_scale
        stalled = bool(r.dnf[0] and r.dnf_reason[0] == "no progress")
        if stalled and self.cfg.reward == "progress":
            reward -= self.cfg.off_track_penalty * self.cfg.reward_scale  # stopping out there is no way out
        terminated = off or stalled or bool(r.dnf[0] and r.dnf_reason[0] in ("left the track", "wrong way"))
        truncated = not terminated and bool(w.done[0])
        info = {"progress_m": progress, "cones_hit": hits, "off_track": off, "lap": lap,
                "laps": int(r.laps[0]), "checkpoints": cps}
        if terminated or truncated:
            info["episode_result"] = w.race.result(0)
        return self._obs(), float(reward), terminated, truncated, info


def register() -> None:
    """Register the env with gymnasium under ENV_ID."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point="training.env:ConeRacerEnv")


def make_vec(n: int, config: EnvConfig | dict | None = None):
    """`n` environments stepped together (gymnasium's SyncVectorEnv), each drawing its own tracks."""
    register()
    cfg = config if isinstance(config, EnvConfig) else EnvConfig.from_dict(config or {})
    return gym.vector.SyncVectorEnv([lambda: ConeRacerEnv(cfg) for _ in range(n)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
