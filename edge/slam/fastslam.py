"""FastSLAM 2.0 for cones (Montemerlo et al. 2003), vectorised over particles and landmarks.

State, struct-of-arrays: poses (N, 3); landmark means (N, M, 2), covariances (N, M, 2, 2),
colours (N, M), seen/missed counts (N, M), an active mask (N, M); log weights (N,). M grows by
doubling (amortised). No Python loop runs over particles.

- `predict(v, yaw_rate, dt)`: odometry moves every particle's pose mean; the control noise
  becomes the pose covariance of the proposal.
- `update(obs)`: for each observation (car-frame x, y with its 2x2 covariance and colour), every
  particle associates it by maximum likelihood among landmarks of a compatible colour (blue never
  matches yellow; unknown matches either) inside a Mahalanobis gate, or starts a new landmark.
  Matched observations refine the particle's pose proposal (the FastSLAM 2.0 step) and multiply
  its weight by their likelihood; the pose is then *sampled* from the refined proposal, and the
  landmark EKFs are updated at the sampled pose. Landmarks in view but not seen lose existence
  and are deleted when it runs out (false positives). Resampling when the effective sample size
  falls below half (systematic, seeded); resampled particles get their own copies of the map.
- Loop closure: landmarks last matched long ago (`loop_closure_after_m` of driving) are searched
  with the drift accrued since; when several observations agree on one rigid correction, the
  particle's prior moves onto the old map before the update (`edge.slam.kernels._closure_correction`).
  Two landmarks of compatible colour that one observation matches and that are one point by their
  covariances are the same cone mapped twice: the one seen fewer times is dropped.
- The back end (`edge/slam/back_end.py`, solved by `edge/slam/pose_graph.py`): the filter hands
  it each frame; while exploring and after each loop closure a pose graph smooths the path and
  the map so far (in a worker thread), applied at a frame a replay reproduces. Every particle
  then takes the smoothed map and the rigid correction of its pose.
- Bad input never raises: non-finite values, time going backwards, empty frames and frames over
  `max_observations` are counted in `health`.

Seeded: all randomness comes from the generator made from `seed`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.sensors.detections import COLOUR_CODE
from edge.slam.back_end import BackEnd
from edge.slam.kernels import (
    Landmarks,
    Settings,
    associate,
    closure_correction_py,
    existence,
    near_slots,
    update_landmarks,
)

UNKNOWN = COLOUR_CODE["unknown"]


@dataclass(frozen=True)
class SlamConfig:
    """FastSLAM 2.0's settings: particles, noise, gates, loop closure and the back end."""
    particles: int = 100
    speed_noise_frac: float = 0.05  # odometry noise, fraction of speed
    speed_noise_mps: float = 0.05
    yaw_rate_noise_radps: float = 0.03
    lateral_noise_frac: float = 0.08  # unmodelled side slip: lateral velocity noise, fraction of speed
    gate_chi2: float = 11.8  # Mahalanobis gate, 2 dof (~99.7 %)
    new_landmark_chi2: float = 16.0  # beyond this for every landmark: a new one
    max_observations: int = 100
    # landmarks a particle may hold: FS tracks have up to about 700 cones; a map that would grow past
    # this is false detections (each update's cost grows with it): new ones are dropped, SLAM unhealthy
    max_landmarks: int = 2048
    # the association's work bound: observations x landmarks near the car it may pair per frame
    # (each pair costs every particle a distance). A flood of false cones beyond it keeps only
    # the nearest observations, counted; no drive of the shipped profiles comes near it
    max_pairs: int = 16384
    max_range_m: float = 15.0
    min_range_m: float = 2.0  # nearer cones fall below the cameras' view
    half_fov_rad: float = 0.7
    existence_seen: float = 1.0
    existence_missed: float = 0.4
    existence_min: float = -0.5
    resample_ess_frac: float = 0.5
    # odometry readings as samples at their stamps: the motion between two integrated with their mean
    # (trapezoid), not the later one held over the interval before it (which runs the heading r dt / 2 ahead)
    odometry_trapezoid: bool = False
    # loop closure (edge/slam/kernels.py `_closure_correction`): landmarks last seen more than
    # loop_closure_after_m of driving ago (0: off) are searched with the drift accrued since added to
    # the pose covariance (position sd drift_pos_frac * d, heading sd drift_heading_radpm * d, capped);
    # when at least loop_closure_min_obs observations agree on one rigid correction that this drift
    # could have made (kernels.CLOSURE_CHI2), the particle's prior moves onto the old map
    loop_closure_after_m: float = 30.0
    drift_pos_frac: float = 0.002
    drift_heading_radpm: float = 5e-5
    drift_max_pos_m: float = 0.3  # never more: a larger shift could match the next cone along the boundary
    drift_max_heading_rad: float = 0.015
    loop_closure_min_obs: int = 3
    merge_chi2: float = 6.0  # two landmarks one observation matches, closer than this by their covariances: one cone
    # the pose-graph back end (edge/slam/pose_graph.py): once the car is back on old ground (a loop
    # closure) and has driven smooth_after_m further, the path and map so far are smoothed (in a
    # worker thread) and the result is applied smooth_apply_frames frames later, whenever it finished,
    # so that a replay reproduces the drive exactly. A closure counts when the car comes back after
    # smooth_min_gap_m of driving without re-observing old landmarks (so once after lap 1, not on and on
    # through lap 2, where every cone was last seen a lap ago).
    smooth: bool = True
    smooth_after_m: float = 7.5
    smooth_apply_frames: int = 12
    # ... plus this many per frame of history: a solve takes about 0.25 ms a frame here (one lap of FSG,
    # 900 frames: 0.2 s), so at 25 Hz it is applied after 4x that (long histories never stall the loop)
    smooth_apply_per_frame: float = 1.0 / 40.0
    smooth_min_gap_m: float = 30.0
    smooth_keyframe_every: int = 1  # frames per pose in the graph (the others ride on its odometry; 3 lost
    # accuracy: their observations take the odometry's uncertainty since the keyframe)
    # while exploring (no old landmark re-observed for smooth_min_gap_m), the recent path every this far
    # driven (0: only at loops): FastSLAM's own estimate drifts about twice as fast as the batch solution
    smooth_every_m: float = 15.0
    smooth_max_frames: int = 6000  # history kept for the graph, 4 min at 25 Hz (older frames are forgotten;
    # a quarter more between trims)
    smooth_assoc_radius_m: float = 1.0
    # options, off by default (docs/slam.md: they make SLAM measured against the truth better, and
    # the shipped model drive worse on the real layouts); CoreConfig.slam / `--slam KEY=VALUE` set them:
    # landmarks this near that no frame saw both of are one cone mapped twice, merged in the graph (m; 0: never)
    smooth_twin_radius_m: float = 0.0
    # the graph's odometry heading noise as a share of the filter's yaw-rate noise, where the yaw rate
    # is a gyro's with its bias learnt (the filter's is widened for the bias and for particle diversity)
    smooth_yaw_noise_share: float = 1.0
    smooth_threaded: bool = True  # False: solved inline when submitted (the same result, applied at the same frame)
    # when a solve is applied: "frames" (smooth_apply_frames after it was submitted, whatever its speed:
    # for harnesses whose world waits; they call wait_due() first so the wait is theirs, see
    # docs/edge-daemon.md) or "ready" (on the car: at the first frame after the adapter reported it
    # finished with mark_ready(); the report is a logged input, so replay applies it at the same frame)
    smooth_apply: str = "frames"
    # map, then localise (docs/slam.md): once the car has done this many laps (0: never) the core
    # asks for the map to be frozen: one more solve of the whole drive, merging the twins nearer than
    # map_freeze_twin_radius_m (pose_graph.merge_twins; 1.0 x track scale for a profile), keeping the
    # landmarks seen map_freeze_min_seen times; from then on no landmark is added, moved or deleted
    map_freeze_laps: int = 0
    map_freeze_twin_radius_m: float = 0.0
    map_freeze_min_seen: int = 2
    seed: int = 0
    use_numba: bool = True  # the compiled association (edge/slam/kernels.py); False: the numpy reference

    @classmethod
    def for_profile(cls, profile, **over) -> "SlamConfig":
        """The settings for a profile's sensors and odometry noise."""
        s, cal = profile.sensors, profile.stereo
        half_fov = math.atan2(cal.image_size[0] / 2.0, cal.K1[0, 0])
        cfg = dict(max_range_m=s.max_range_m, min_range_m=0.15 * s.max_range_m, half_fov_rad=0.9 * half_fov,
                   speed_noise_frac=max(0.02, 2 * s.odom_speed_noise_frac),
                   yaw_rate_noise_radps=max(0.01, 2 * s.yaw_rate_noise_radps + 2 * s.yaw_rate_bias_radps),
                   # loop closure in units of the cameras' range (drift per range driven) and of the
                   # track scale (the cone spacing that bounds a safe correction)
                   loop_closure_after_m=2.0 * s.max_range_m, drift_heading_radpm=7.5e-4 / s.max_range_m,
                   drift_max_pos_m=0.3 * profile.track.scale,
                   # the back end's distances in the same units
                   smooth_after_m=0.5 * s.max_range_m, smooth_min_gap_m=2.0 * s.max_range_m,
                   smooth_every_m=1.0 * s.max_range_m,
                   smooth_assoc_radius_m=1.0 * profile.track.scale,
                   map_freeze_twin_radius_m=1.0 * profile.track.scale)
        cfg.update(over)
        return cls(**cfg)

    @classmethod
    def parse_overrides(cls, items) -> dict:
        """Typed SlamConfig overrides from a dict (a TOML [slam] section, CoreConfig.slam) or from
        KEY=VALUE strings (VALUE in TOML syntax, as `--set`); an unknown key or a value of the wrong
        type is a ConeracerError naming it."""
        from dataclasses import fields

        from edge.errors import ConeracerError
        from edge.runtime.config import parse_assignment

        types = {f.name: type(f.default) for f in fields(cls)}
        pairs = items.items() if isinstance(items, dict) else [
            parse_assignment(x, "SLAM setting", "smooth_yaw_noise_share=0.5") for x in items]
        out = {}
        for key, val in pairs:
            if key not in types:
                raise ConeracerError(f"SLAM setting {key!r} does not exist; settings: {', '.join(sorted(types))}")
            want = types[key]
            number = isinstance(val, (int, float)) and not isinstance(val, bool)
            if want is int and number and float(val).is_integer():
                val = int(val)
            elif want is float and number:
                val = float(val)
            elif want is str and isinstance(val, str):
                pass
            elif not (want is bool and isinstance(val, bool)):
                kind = {bool: "true or false", int: "a whole number"}.get(want, "a number")
                raise ConeracerError(f"SLAM setting {key}={val!r}: want {kind}")
            out[key] = val
        return out


@dataclass
class Health:
    """What SLAM counts and measures of itself (refused inputs, caps, closures, fix rates)."""
    updates: int = 0
    predicts: int = 0
    non_finite_inputs: int = 0
    time_backwards: int = 0
    empty_frames: int = 0
    capped_observations: int = 0
    budget_observations: int = 0  # observations left out by the max_pairs work bound
    peak_pairs: int = 0  # the most observation x near-landmark pairs of one frame (against max_pairs)
    # what the cameras keep correcting in the motion the odometry predicted, per second (averaged
    # over FIX_TAU_S; loop-closure frames left out): heading (a gyro's bias shows here) and travel
    # along the heading (a wheel-speed bias). The supervisor watches them (edge/runtime/supervisor.py)
    heading_fix_radps: float = 0.0
    travel_fix_mps: float = 0.0
    new_landmarks_ps: float = 0.0  # new landmarks a second (a particle's), averaged over FIX_TAU_S: false cones
    resamples: int = 0
    new_landmarks: int = 0
    deleted_landmarks: int = 0
    loop_closures: int = 0  # particle-frames whose prior a loop closure moved onto the old map
    merged_landmarks: int = 0  # landmarks dropped as a twin of another (the same cone mapped twice)
    smoothings: int = 0  # pose-graph smoothings applied to the map and the particles
    smoothings_refused: int = 0  # solved but not applied (no gain, or a correction beyond the bounds)
    map_full_frames: int = 0  # frames whose new landmarks found no room (max_landmarks): unhealthy
    map_frozen: bool = False  # the map is fixed (map_freeze_laps): SLAM localises on it
    unmapped_observations: int = 0  # since the freeze: observations no landmark of the map explains
    last_ess: float = 0.0
    healthy: bool = True

    def as_dict(self) -> dict:
        """As plain data (health)."""
        return dict(self.__dict__)


FIX_TAU_S = 2.0  # the averaging time of Health.heading_fix_radps / travel_fix_mps
MAP_FIELDS = ("lm", "lm_cov", "lm_colour", "lm_seen", "lm_exist", "active", "lm_last", "lm_odo")  # per particle


def _rot(theta):
    c, s = np.cos(theta), np.sin(theta)
    return c, s


def _inv2(a):
    """Inverse and determinant of (..., 2, 2) matrices."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    inv = np.empty_like(a)
    inv[..., 0, 0] = a[..., 1, 1]
    inv[..., 1, 1] = a[..., 0, 0]
    inv[..., 0, 1] = -a[..., 0, 1]
    inv[..., 1, 0] = -a[..., 1, 0]
    return inv / det[..., None, None], det


class FastSlam:
    """FastSLAM 2.0 (Montemerlo et al.) over cone landmarks, with a pose-graph back end (module docstring)."""

    def __init__(self, config: SlamConfig = SlamConfig(), start_pose=(0.0, 0.0, 0.0)):
        self.cfg = config
        self.kernels = config.use_numba and associate is not None  # else the numpy reference path
        self.settings = Settings.of(config, UNKNOWN)  # what the kernels read of the config
        n = config.particles
        self.rng = np.random.default_rng(config.seed)
        self.pose = np.tile(np.asarray(start_pose, float), (n, 1))
        self.pose_cov = np.zeros((3, 3))  # proposal covariance accumulated since the last update
        self.logw = np.zeros(n)
        self._alloc(16)
        self.t: float | None = None
        self._fix_t: float | None = None  # the last frame's time, for Health's fix rates
        self._spare: dict = {}  # resampling's second set of map buffers (MAP_FIELDS), swapped each time
        self.odo_m = 0.0  # distance driven (odometer), m
        self.health = Health()
        self._last_odo: tuple[float, float, float] | None = None  # the odometry reading before (trapezoid)
        self._map_full = False  # this update dropped new landmarks for want of room
        self.back = BackEnd(self)  # the history and the pose-graph solves (edge/slam/back_end.py)
        self.frozen = False  # map_freeze_laps: the map is fixed, the filter only localises on it
        self._freeze_asked = False  # freeze once the solve of the whole drive is applied
        if config.smooth:
            import edge.slam.pose_graph  # noqa: F401  (now, not in the step of the first smoothing: scipy takes 0.1 s)
        if config.smooth_apply not in ("frames", "ready"):
            from edge.errors import ConeracerError

            raise ConeracerError(f"SLAM setting smooth_apply={config.smooth_apply!r}: use frames or ready")

    # -- storage ---------------------------------------------------------------------------
    def _alloc(self, m: int) -> None:
        n = self.cfg.particles
        self.lm = np.zeros((n, m, 2))
        self.lm_cov = np.tile(np.eye(2), (n, m, 1, 1))
        self.lm_colour = np.full((n, m), UNKNOWN, np.int8)
        self.lm_seen = np.zeros((n, m), np.int32)
        self.lm_exist = np.zeros((n, m))
        self.active = np.zeros((n, m), bool)
        self.lm_last = np.full((n, m), -np.inf)  # time each landmark was last matched or created
        self.lm_odo = np.zeros((n, m))  # odometer when each landmark was last matched or created

    def _grow(self) -> None:
        old = (self.lm, self.lm_cov, self.lm_colour, self.lm_seen, self.lm_exist, self.active, self.lm_last, self.lm_odo)
        m = old[0].shape[1]
        self._spare.clear()  # the wrong size now: the next resample makes new ones
        self._alloc(2 * m)
        for new, o in zip((self.lm, self.lm_cov, self.lm_colour, self.lm_seen, self.lm_exist, self.active, self.lm_last,
                           self.lm_odo), old):
            new[:, :m] = o

    @property
    def capacity(self) -> int:
        """Landmark slots each particle has (the map grows by doubling)."""
        return self.lm.shape[1]

    @property
    def landmarks(self) -> Landmarks:
        """The maps as the kernels take them (a view: the same arrays, updated in place)."""
        return Landmarks(self.lm, self.lm_cov, self.lm_colour, self.lm_seen, self.lm_exist, self.active, self.lm_last,
                         self.lm_odo)

    # -- motion ----------------------------------------------------------------------------
    def predict(self, v: float, yaw_rate: float, t: float, slip_rad: float = 0.0, gyro: bool = False) -> None:
        """Odometry read at time t: speed, yaw rate and the side-slip angle between heading and
        travel (the bicycle model's beta from the measured steering), held over the interval since
        the last call (with `odometry_trapezoid`, averaged with the reading before; the first call
        only starts the clock). gyro: the yaw rate is a gyro's,
        its bias learnt at standstill; the back end then takes `smooth_yaw_noise_share` of the
        filter's yaw noise (an unlearnt bias, or a yaw rate from the steering, keeps all of it)."""
        if not (math.isfinite(v) and math.isfinite(yaw_rate) and math.isfinite(t) and math.isfinite(slip_rad)):
            self.health.non_finite_inputs += 1
            return
        if self.t is None:
            self.t = t
            self._last_odo = (v, yaw_rate, slip_rad)
            return
        dt = t - self.t
        if dt < 0:
            self.health.time_backwards += 1
            return
        self.t = t
        if dt == 0:
            return
        self.health.predicts += 1
        c = self.cfg
        if c.odometry_trapezoid:
            last = self._last_odo
            self._last_odo = (v, yaw_rate, slip_rad)
            if last is not None:
                v, yaw_rate, slip_rad = 0.5 * (v + last[0]), 0.5 * (yaw_rate + last[1]), 0.5 * (slip_rad + last[2])
        th = self.pose[:, 2] + 0.5 * yaw_rate * dt + slip_rad
        cos, sin = np.cos(th), np.sin(th)
        self.pose[:, 0] += v * dt * cos
        self.pose[:, 1] += v * dt * sin
        self.pose[:, 2] += yaw_rate * dt
        self.odo_m += abs(v) * dt
        # proposal covariance in pose space from the control noise (mean direction of travel):
        # along-track speed, lateral (slip) speed and yaw rate
        sv = c.speed_noise_mps + c.speed_noise_frac * abs(v)
        sl = c.speed_noise_mps + c.lateral_noise_frac * abs(v)
        sw = c.yaw_rate_noise_radps
        ch, sh = float(np.mean(cos)), float(np.mean(sin))
        gu = np.array([[dt * ch, -dt * sh, -0.5 * v * dt * dt * sh],
                       [dt * sh, dt * ch, 0.5 * v * dt * dt * ch],
                       [0.0, 0.0, dt]])
        q = np.diag([sv * sv, sl * sl, sw * sw])
        self.pose_cov += gu @ q @ gu.T
        if c.smooth and not self.frozen:  # the same motion in the last frame's coordinates, for the back end
            self.back.add_motion(v, yaw_rate, dt, slip_rad, q, gyro)

    # -- observations ----------------------------------------------------------------------
    # -- one frame: FastSLAM 2.0's steps after predict() ------------------------------------
    def update(self, xy: np.ndarray, cov: np.ndarray, colour: np.ndarray, t: float | None = None,
               confidence: np.ndarray | None = None) -> None:
        """One frame of observations in the car frame: xy (K, 2), cov (K, 2, 2), colour (K,).

        The paper's steps, after `predict`: (1) each particle's proposal, refined by the
        observations it associates with its landmarks; (2) its pose sampled from that proposal;
        (3) the landmark EKFs, new landmarks and existence counts; (4) the weights normalised and
        resampled when degenerate. Then the frame goes to the back end's history."""
        c = self.cfg
        obs = self._observations(xy, cov, colour, t)
        if obs is None:
            return  # refused: time ran backwards
        best = int(np.argmax(self.logw))
        seen_odo = self.lm_odo[best].copy() if c.smooth else None  # odometer when its landmarks were last seen
        closures, new0 = self.health.loop_closures, self.health.new_landmarks
        matched = None
        if len(obs[0]) == 0:  # nothing seen: each particle keeps its prediction
            self.health.empty_frames += 1
            self._sample_poses(None, None)
        else:
            prior = self.estimate()[0]
            obs, slots, mu, sig, matched, used = self._associate(*obs)
            self._sample_poses(mu, sig)
            if self.frozen:
                self._mark_seen(matched, used)
            else:
                self._update_landmarks(*obs, matched, used, slots)
            self.last_matched = matched  # (K, N): landmark per observation and particle, -1 none, -2 new
            self._normalise_and_resample()
            self._track_fix(prior, t, self.health.loop_closures > closures, (self.health.new_landmarks - new0) / c.particles)
        if c.smooth and not self.frozen:
            self.back.record(obs, matched, best, seen_odo, closures)
        if self._freeze_asked and not self.frozen and self.back.pending_job() is None and not self.back.finishing:
            self._freeze_now()

    # -- map, then localise ----------------------------------------------------------------
    def freeze_map(self) -> None:
        """Fix the map (map_freeze_laps): one more solve of the whole drive (as `finish`, merging
        twins), and from the frame it is applied on, the particles localise on the map as it then
        is: no landmark added, moved, merged or deleted, nothing more for the back end. The
        loop-closure search stays: it is what brings a pose that lost the map back onto it."""
        if self.frozen or self._freeze_asked:
            return
        self._freeze_asked = True
        if not self.back.finish(twin_radius_m=self.cfg.map_freeze_twin_radius_m):
            self._freeze_now()  # nothing to solve (smooth off, or no frames yet)

    def _freeze_now(self) -> None:
        self.frozen = self.health.map_frozen = True
        self.active &= self.lm_seen >= self.cfg.map_freeze_min_seen
        self.settings = self.settings._replace(merge_chi2=0.0)  # a fixed map: no landmark merged away

    def _stamp_seen(self, used) -> None:
        """The landmarks matched this frame were last seen now, at this odometer reading."""
        if self.t is not None:
            self.lm_last[used] = self.t
        self.lm_odo[used] = self.odo_m

    def _mark_seen(self, matched, used) -> None:
        """On a frozen map: the landmarks matched this frame were seen now (the policy's view takes
        recently seen ones); what no landmark explains is counted, not mapped."""
        self._stamp_seen(used)
        self.health.unmapped_observations += int((matched[:, int(np.argmax(self.logw))] == -2).sum())

    def _observations(self, xy, cov, colour, t):
        """The frame's usable observations (xy, cov, colour): non-finite ones dropped, at most
        max_observations (the nearest, best measured). None: the frame is refused (time ran backwards)."""
        c = self.cfg
        xy = np.asarray(xy, float).reshape(-1, 2)
        cov = np.asarray(cov, float).reshape(-1, 2, 2)
        colour = np.asarray(colour).reshape(-1)
        if t is not None and self.t is not None and t < self.t - 1e-9:
            self.health.time_backwards += 1
            return None
        ok = np.all(np.isfinite(xy), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
        self.health.non_finite_inputs += int((~ok).sum())
        xy, cov, colour = xy[ok], cov[ok], colour[ok]
        if len(xy) > c.max_observations:
            self.health.capped_observations += len(xy) - c.max_observations
            order = np.argsort(np.hypot(xy[:, 0], xy[:, 1]))[: c.max_observations]
            xy, cov, colour = xy[order], cov[order], colour[order]
        return xy, cov, colour

    def _associate(self, xy, cov, colour):
        """Step 1: every particle's FastSLAM 2.0 proposal (mu, sig) from its prediction, refined by
        each observation it associates inside the gate; its weight by their likelihoods. Returns
        the observations used (the work bound may drop the farthest), the near slots searched,
        mu, sig, matched (K, N: landmark slot, -1 none, -2 new) and used (N, M)."""
        c = self.cfg
        self.health.updates += 1
        n = c.particles
        mu = self.pose.copy()  # proposal means (N, 3)
        sig = np.tile(self.pose_cov + np.diag([1e-6, 1e-6, 1e-8]), (n, 1, 1))  # proposal covariances
        used = np.zeros_like(self.active)
        closures = np.zeros(n, bool)  # particles whose prior a loop closure moved this frame
        merged = np.zeros(n, np.int64)  # landmarks merged into a twin, per particle
        slots = self._near_slots(mu)
        m_near = len(slots)
        pairs = len(xy) * m_near
        self.health.peak_pairs = max(self.health.peak_pairs, pairs)
        if pairs > c.max_pairs:
            keep = max(1, c.max_pairs // m_near)
            self.health.budget_observations += len(xy) - keep
            order = np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable")[:keep]
            xy, cov, colour = xy[order], cov[order], colour[order]
        matched = np.full((len(xy), n), -1)
        kk = min(4, m_near)
        if self.kernels:
            associate(mu, sig, self.landmarks, slots, xy, cov, colour.astype(np.int8), kk, self.odo_m, self.settings,
                      self.logw, matched, used, closures, merged)
        else:
            self._associate_reference(mu, sig, xy, cov, colour, slots, kk, matched, used, closures, merged)
        self.health.loop_closures += int(closures.sum())
        self.health.merged_landmarks += int(merged.sum())
        return (xy, cov, colour), slots, mu, sig, matched, used

    def _near_slots(self, mu) -> np.ndarray:
        """Only landmarks near the car (in some particle) can match this frame: every observation is
        within range, a match within the gate of it. The rest of the map is left out of the search."""
        reach = 1.5 * self.cfg.max_range_m + 1.0
        if self.kernels:
            buf = np.empty(self.active.shape[1], np.int64)
            return buf[:near_slots(self.lm, self.active, mu, reach * reach, buf)]
        # only the slots in use matter (landmarks fill from slot 0; deletions leave holes)
        in_use = np.flatnonzero(self.active.any(axis=0))
        m_used = int(in_use[-1]) + 1 if len(in_use) else 0
        near = ((self.lm[:, :m_used, 0] - mu[:, :1]) ** 2 + (self.lm[:, :m_used, 1] - mu[:, 1:2]) ** 2 < reach * reach)
        return np.flatnonzero((near & self.active[:, :m_used]).any(axis=0))

    def _associate_reference(self, mu, sig, xy, cov, colour, slots, kk, matched, used, closures, merged) -> None:
        """The numpy reference of the compiled `associate`: one pass over all particles per observation."""
        c = self.cfg
        n = c.particles
        ar = np.arange(n)
        m_near = len(slots)
        self._closure_reference(mu, sig, xy, cov, colour, slots, kk, closures)
        lm_x, lm_y = self.lm[:, slots, 0], self.lm[:, slots, 1]
        # availability per observed colour, computed once per frame; a used landmark leaves them all
        avail = {None: self.active[:, slots].copy()}
        unknown_lm = self.lm_colour[:, slots] == UNKNOWN
        for code in np.unique(colour):
            if code != UNKNOWN:
                avail[int(code)] = avail[None] & ((self.lm_colour[:, slots] == code) | unknown_lm)
        for j in range(len(xy)):
            z, r = xy[j], cov[j]
            cth, sth = _rot(mu[:, 2])
            if kk == 0:
                matched[j, :] = -2
                _, r_det = _inv2(r)
                self.logw += -0.5 * (c.new_landmark_chi2 + np.log((2 * np.pi) ** 2 * r_det))
                continue
            # candidates: the few landmarks nearest the observation's world position in each particle
            zwx = mu[:, 0] + cth * z[0] - sth * z[1]
            zwy = mu[:, 1] + sth * z[0] + cth * z[1]
            ok = avail[None if colour[j] == UNKNOWN else int(colour[j])]
            dx = lm_x - zwx[:, None]
            dy = lm_y - zwy[:, None]
            e2 = dx * dx + dy * dy
            e2[~ok] = np.inf
            cand = np.argpartition(e2, kk - 1, axis=1)[:, :kk] if kk < m_near else np.tile(np.arange(kk), (n, 1))
            # nearest first, as the kernel lists them (the twin merge below walks them in order)
            cand = np.take_along_axis(cand, np.argsort(np.take_along_axis(e2, cand, axis=1), axis=1, kind="stable"), axis=1)
            cslot = slots[cand]  # candidates' slots in the full map
            lm = self.lm[ar[:, None], cslot]  # (N, K, 2)
            lm_cov = self.lm_cov[ar[:, None], cslot]
            d = lm - mu[:, None, :2]
            zh = np.stack([cth[:, None] * d[..., 0] + sth[:, None] * d[..., 1],
                           -sth[:, None] * d[..., 0] + cth[:, None] * d[..., 1]], axis=-1)
            nu = z - zh
            # Jacobians: Hm = R', Hx = [-R' | dR'/dth (m - p)]
            hm = np.empty((n, 2, 2))
            hm[:, 0, 0], hm[:, 0, 1], hm[:, 1, 0], hm[:, 1, 1] = cth, sth, -sth, cth
            s = hm[:, None] @ lm_cov @ np.swapaxes(hm, 1, 2)[:, None] + r
            # pose uncertainty enters the association through Hx sig Hx'
            hx = np.zeros((n, kk, 2, 3))
            hx[..., :2, :2] = -hm[:, None]
            hx[..., 0, 2] = zh[..., 1]
            hx[..., 1, 2] = -zh[..., 0]
            l_cov = s + hx @ sig[:, None] @ np.swapaxes(hx, 2, 3)
            l_inv, l_det = _inv2(l_cov)
            d2 = (nu[..., None, :] @ l_inv @ nu[..., :, None])[..., 0, 0]
            d2 = np.where(np.isfinite(np.take_along_axis(e2, cand, axis=1)), d2, np.inf)
            best = np.argmin(d2, axis=1)
            best_d2 = d2[ar, best]
            hit = best_d2 < c.gate_chi2
            if hit.any():
                k = best[hit]  # index among the candidates
                h = hx[hit, k]  # (H, 2, 3)
                s_inv, _ = _inv2(s[hit, k])
                sig_h = sig[hit]
                # FastSLAM 2.0 proposal: Sigma = (Hx' S^-1 Hx + Sigma^-1)^-1, mu += Sigma Hx' S^-1 nu
                ht = np.swapaxes(h, 1, 2)
                new_sig = np.linalg.inv(ht @ s_inv @ h + np.linalg.inv(sig_h))
                gain = new_sig @ ht @ s_inv
                mu[hit] += (gain @ nu[hit, k][..., None])[..., 0]
                sig[hit] = new_sig
                self.logw[hit] += -0.5 * (best_d2[hit] + np.log((2 * np.pi) ** 2 * l_det[hit, k]))
                rows = np.flatnonzero(hit)
                win = self._merge_twins_reference(rows, best[hit], cand[hit], d2[hit], slots, avail, merged)
                local_idx = cand[rows, win]
                lm_idx = slots[local_idx]
                matched[j, hit] = lm_idx
                used[rows, lm_idx] = True
                for a in avail.values():
                    a[rows, local_idx] = False
                    a[rows, cand[rows, best[hit]]] = False
            miss = ~hit
            if miss.any():
                # the weight of a new landmark: the likelihood at the new-landmark threshold
                _, r_det = _inv2(r)
                self.logw[miss] += -0.5 * (c.new_landmark_chi2 + np.log((2 * np.pi) ** 2 * r_det))
                # between the gate and the new-landmark threshold it is ambiguous: neither
                far = miss & (best_d2 > c.new_landmark_chi2)
                matched[j, far] = -2  # new landmark, placed after the pose is sampled

    def _track_fix(self, prior: np.ndarray, t: float | None, closed: bool, new: float) -> None:
        """Average what this frame's observations moved the pose off the odometry's prediction, and
        how many landmarks it added."""
        last, self._fix_t = self._fix_t, t
        if t is None or last is None or not 0.0 < t - last <= 0.5:
            return
        dt = t - last
        a = min(1.0, dt / FIX_TAU_S)
        h = self.health
        h.new_landmarks_ps += a * (new / dt - h.new_landmarks_ps)
        if closed:
            return  # a loop closure's jump is the map's correction, not the odometry's
        post = self.estimate()[0]
        dth = (post[2] - prior[2] + math.pi) % (2 * math.pi) - math.pi
        along = math.cos(prior[2]) * (post[0] - prior[0]) + math.sin(prior[2]) * (post[1] - prior[1])
        h.heading_fix_radps += a * (dth / dt - h.heading_fix_radps)
        h.travel_fix_mps += a * (along / dt - h.travel_fix_mps)

    def _merge_twins_reference(self, rows, best, cand, d2, slots, avail, merged) -> np.ndarray:
        """The kernel's twin merge for the numpy path: for the particles `rows` whose best candidate
        (column `best` of `cand`) matched, every other candidate inside the gate that is one point with
        the current winner by their covariances is merged (the one seen fewer times is dropped).
        Returns the winning candidate column per row."""
        c = self.cfg
        win = best.copy()
        if self.settings.merge_chi2 <= 0.0:
            return win
        r = np.arange(len(rows))
        for a in range(cand.shape[1]):
            ok = (a != best) & (d2[:, a] < c.gate_chi2)
            if not ok.any():
                continue
            ws, bs = slots[cand[r, win]], slots[cand[:, a]]
            d = self.lm[rows, ws] - self.lm[rows, bs]
            p_inv, _ = _inv2(self.lm_cov[rows, ws] + self.lm_cov[rows, bs])
            md2 = (d[:, None, :] @ p_inv @ d[:, :, None])[:, 0, 0]
            cw, cb = self.lm_colour[rows, ws], self.lm_colour[rows, bs]
            m = ok & (md2 < self.settings.merge_chi2) & ((cw == cb) | (cw == UNKNOWN) | (cb == UNKNOWN))
            if not m.any():
                continue
            b_wins = m & (self.lm_seen[rows, bs] > self.lm_seen[rows, ws])
            lose_local = np.where(b_wins, cand[r, win], cand[:, a])
            mr = np.flatnonzero(m)
            self.active[rows[mr], slots[lose_local[mr]]] = False
            for av in avail.values():
                av[rows[mr], lose_local[mr]] = False
            np.add.at(merged, rows[mr], 1)
            win = np.where(b_wins, a, win)
        return win

    def _closure_reference(self, mu, sig, xy, cov, colour, slots, kk, closures) -> None:
        """Loop closure for the numpy reference path: the kernel's own per-particle search
        (`edge.slam.kernels._closure_correction` run as Python), for the particles that have a
        landmark near the car last seen more than `loop_closure_after_m` ago. This is the reference
        path's one loop over particles; the compiled path is the one the car runs."""
        after_m = self.settings.loop_closure_after_m
        if after_m <= 0.0 or kk == 0 or len(slots) == 0:
            return
        old = (self.active[:, slots] & (self.odo_m - self.lm_odo[:, slots] > after_m)).any(axis=1)
        if not old.any():
            return
        fn = closure_correction_py
        ns, nobs = len(slots), len(xy)
        e2, cand, cande = np.empty(ns), np.empty(max(kk, 1), np.int64), np.empty(max(kk, 1))
        sg, hz, hl, hc, corr = np.empty((3, 3)), np.empty((nobs, 2)), np.empty((nobs, 2)), np.empty(nobs, np.int64), np.zeros(3)
        col8 = colour.astype(np.int8)
        for i in np.flatnonzero(old):
            act = self.active[i, slots] & (self.odo_m - self.lm_odo[i, slots] > after_m)
            osl = slots[act].astype(np.int64)
            ncol = self.lm_colour[i, osl].astype(np.int64)
            if fn(i, mu, sig, self.landmarks, osl, ncol, xy, cov, col8, min(kk, len(osl)), self.odo_m, self.settings,
                  (e2[:len(osl)], cand, cande, sg, hz, hl, hc, corr)):
                mu[i] += corr
                sig[i] += np.diag((0.25 * corr) ** 2)
                closures[i] = True

    def _sample_poses(self, mu, sig) -> None:
        """Sample each particle's pose from its proposal (or the prediction when nothing matched)."""
        n = self.cfg.particles
        if sig is None:
            sig = np.tile(self.pose_cov + np.diag([1e-9, 1e-9, 1e-12]), (n, 1, 1))
            mu = self.pose
        chol = np.linalg.cholesky(0.5 * (sig + np.transpose(sig, (0, 2, 1))) + np.eye(3) * 1e-12)
        self.pose = mu + (chol @ self.rng.standard_normal((n, 3, 1)))[..., 0]
        self.pose[:, 2] = (self.pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
        self.pose_cov = np.zeros((3, 3))

    def _update_landmarks(self, xy, cov, colour, matched, used, slots) -> None:
        c = self.cfg
        n = c.particles
        if self.kernels:
            need = int((matched == -2).sum(axis=0).max()) if len(xy) else 0
            while need and int((~self.active).sum(axis=1).min()) < need:
                if 2 * self.capacity > c.max_landmarks:
                    self._map_full = True  # the kernel skips the new landmarks that find no slot
                    break
                self._grow()
                used = np.pad(used, ((0, 0), (0, self.capacity - used.shape[1])))
            lmk, st = self.landmarks, self.settings
            self.health.new_landmarks += update_landmarks(self.pose, lmk, used, xy, cov, colour.astype(np.int8), matched, st)
            self.health.deleted_landmarks += existence(self.pose, lmk, used, slots, 0.0 if self.t is None else self.t,
                                                       self.t is not None, self.odo_m, st)
            return
        cth, sth = _rot(self.pose[:, 2])
        rot = np.empty((n, 2, 2))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = cth, -sth, sth, cth
        used = self._ekf_numpy(xy, cov, colour, matched, used, rot)
        # existence: landmarks in view that nothing matched lose some; delete the exhausted. Only
        # the slots near the car can be in view (the rest of the map is left alone)
        d = self.lm[:, slots] - self.pose[:, None, :2]
        fwd = cth[:, None] * d[..., 0] + sth[:, None] * d[..., 1]
        left = -sth[:, None] * d[..., 0] + cth[:, None] * d[..., 1]
        rng_m = np.hypot(fwd, left)
        act = self.active[:, slots]
        in_view = act & (rng_m < 0.9 * c.max_range_m) & (rng_m > c.min_range_m) & \
            (np.abs(np.arctan2(left, fwd)) < c.half_fov_rad)
        missed = in_view & ~used[:, slots]
        self._stamp_seen(used)
        ex = self.lm_exist[:, slots]
        ex[missed] -= c.existence_missed
        self.lm_exist[:, slots] = ex
        dead = act & (ex < c.existence_min)
        self.health.deleted_landmarks += int(dead.sum())
        self.active[:, slots] = act & ~dead

    def _ekf_numpy(self, xy, cov, colour, matched, used, rot) -> np.ndarray:
        """The numpy reference of the kernel's landmark step: EKFs of matched landmarks, new ones
        in the first free slot (growing the map when a particle is full). Returns `used`."""
        c = self.cfg
        for j in range(len(xy)):
            z, r = xy[j], cov[j]
            idx = np.flatnonzero(matched[j] >= 0)
            if len(idx):
                k = matched[j, idx]
                m = self.lm[idx, k]
                hm = np.transpose(rot[idx], (0, 2, 1))
                d = m - self.pose[idx, :2]
                zh = (hm @ d[..., None])[..., 0]
                p = self.lm_cov[idx, k]
                s = hm @ p @ np.swapaxes(hm, 1, 2) + r
                s_inv, _ = _inv2(s)
                gain = p @ np.swapaxes(hm, 1, 2) @ s_inv
                self.lm[idx, k] = m + (gain @ (z - zh)[..., None])[..., 0]
                self.lm_cov[idx, k] = p - gain @ hm @ p
                self.lm_seen[idx, k] += 1
                self.lm_exist[idx, k] += c.existence_seen
                upd = colour[j] != UNKNOWN
                if upd:
                    unknown = self.lm_colour[idx, k] == UNKNOWN
                    self.lm_colour[idx[unknown], k[unknown]] = colour[j]
            new = np.flatnonzero(matched[j] == -2)
            if len(new):
                full = self.active[new].all(axis=1)
                if full.any() and 2 * self.capacity > c.max_landmarks:
                    self._map_full = True
                    new = new[~full]
                elif full.any():
                    self._grow()
                    used = np.pad(used, ((0, 0), (0, self.capacity - used.shape[1])))
            if len(new):
                slot = np.argmin(self.active[new], axis=1)  # first free slot per particle
                world = self.pose[new, :2] + rot[new] @ z
                self.lm[new, slot] = world
                self.lm_cov[new, slot] = rot[new] @ r @ np.swapaxes(rot[new], 1, 2)
                self.lm_colour[new, slot] = colour[j]
                self.lm_seen[new, slot] = 1
                self.lm_exist[new, slot] = c.existence_seen
                self.active[new, slot] = True
                used[new, slot] = True
                self.health.new_landmarks += len(new)
        return used

    def _normalise_and_resample(self) -> None:
        lw = self.logw - np.max(self.logw)
        w = np.exp(lw)
        w /= w.sum()
        ess = 1.0 / np.sum(w * w)
        self.health.last_ess = float(ess)
        self.health.healthy = bool(np.all(np.isfinite(self.pose)) and np.isfinite(ess)) and not self._map_full
        if self._map_full:
            self.health.map_full_frames += 1
            self._map_full = False
        if ess < self.cfg.resample_ess_frac * self.cfg.particles:
            idx = self._systematic_resample(w)
            self.pose = self.pose[idx]
            # real copies (no two particles share landmark storage afterwards), into the buffers the
            # last resample left: no allocation, so no fresh pages to fault in (at a full map a
            # fancy-indexed copy of 14 MB took 3-13 ms, the worst of a detection frame's steps)
            for name in MAP_FIELDS:
                a = getattr(self, name)
                spare = self._spare.get(name)
                if spare is None or spare.shape != a.shape:
                    spare = np.empty_like(a)
                np.take(a, idx, axis=0, out=spare)
                self._spare[name] = a
                setattr(self, name, spare)
            self.logw = np.zeros(self.cfg.particles)
            self.health.resamples += 1
        else:
            self.logw = np.log(np.maximum(w, 1e-300))

    def _systematic_resample(self, w: np.ndarray) -> np.ndarray:
        """Systematic resampling as filterpy's `systematic_resample`, but drawing its one offset from
        this filter's seeded generator (filterpy draws from numpy's global state, which would make a
        seeded run depend on whatever else used it)."""
        n = len(w)
        positions = (self.rng.random() + np.arange(n)) / n
        cumulative = np.cumsum(w)
        cumulative[-1] = 1.0
        return np.searchsorted(cumulative, positions)

    # -- the back end (edge/slam/back_end.py) --------------------------------------------------
    def finish(self, wait: bool = False) -> bool:
        """The drive is over: one more solve of the whole history (BackEnd.finish); none on a
        frozen map (it was solved when it froze)."""
        return False if self.frozen else self.back.finish(wait)

    def settle(self) -> None:
        """Wait for the solve in flight (and a finish behind it) and apply it now (BackEnd.settle)."""
        self.back.settle()

    def pending_job(self) -> int | None:
        """The id of the solve in flight, or None."""
        return self.back.pending_job()

    def poll_ready(self) -> int | None:
        """The id of a finished solve not yet reported, never blocking (BackEnd.poll_ready)."""
        return self.back.poll_ready()

    def mark_ready(self, job: int) -> bool:
        """The adapter saw solve `job` finish (BackEnd.mark_ready)."""
        return self.back.mark_ready(job)

    def wait_due(self) -> None:
        """For a harness whose world waits: wait for a solve the next frame applies (BackEnd.wait_due)."""
        self.back.wait_due()

    def history(self) -> dict:
        """The back end's record of the drive (BackEnd.history)."""
        return self.back.history()

    # -- outputs ---------------------------------------------------------------------------
    def weights(self) -> np.ndarray:
        """The particles' normalised weights."""
        w = np.exp(self.logw - self.logw.max())
        return w / w.sum()

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mean pose (circular mean of heading) and its covariance."""
        w = self.weights()
        x = w @ self.pose[:, :2]
        th = math.atan2(float(w @ np.sin(self.pose[:, 2])), float(w @ np.cos(self.pose[:, 2])))
        mean = np.array([x[0], x[1], th])
        d = self.pose - mean
        d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
        return mean, (w[:, None] * d).T @ d

    def best_map(self) -> dict:
        """The most likely particle's landmarks: positions, covariances, colours, observation counts."""
        i = int(np.argmax(self.logw))
        a = self.active[i]
        return {"xy": self.lm[i, a].copy(), "cov": self.lm_cov[i, a].copy(), "colour": self.lm_colour[i, a].copy(),
                "seen": self.lm_seen[i, a].copy(), "last_seen_s": self.lm_last[i, a].copy(), "particle": i}
