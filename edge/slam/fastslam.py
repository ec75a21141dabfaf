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
- The back end (`edge/slam/pose_graph.py`): the filter keeps a history of its frames and, while
  exploring and after each loop closure, has a pose graph smooth the path and the map so far (in
  a worker thread); the result is applied a number of frames later that depends on the
  history's length only, so replay is exact.
  Every particle then takes the smoothed map and the rigid correction of its pose.
- Bad input never raises: non-finite values, time going backwards, empty frames and frames over
  `max_observations` are counted in `health`.

Seeded: all randomness comes from the generator made from `seed`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from edge.sensors.detections import COLOUR_CODE
from edge.slam.kernels import (Landmarks, Settings, associate, closure_correction_py, existence, near_slots,
                               update_landmarks)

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
                   smooth_assoc_radius_m=1.0 * profile.track.scale)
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
    last_ess: float = 0.0
    healthy: bool = True

    def as_dict(self) -> dict:
        """As plain data (health)."""
        return dict(self.__dict__)


_EXECUTOR = None
FIX_TAU_S = 2.0
MAP_FIELDS = ("lm", "lm_cov", "lm_colour", "lm_seen", "lm_exist", "active", "lm_last", "lm_odo")  # per particle  # the averaging time of Health.heading_fix_radps / travel_fix_mps


def _executor():
    """One worker thread per process for the back end's solves (scipy releases the GIL in them)."""
    global _EXECUTOR
    if _EXECUTOR is None:
        from concurrent.futures import ThreadPoolExecutor

        _EXECUTOR = ThreadPoolExecutor(1, thread_name_prefix="slam-smoother")
    return _EXECUTOR


def _smooth_job(est, odo, odo_cov, obs, lm, lm_cov, lm_colour, every, cfg):
    """The back end's solve (run in the worker thread): the frames' observations packed, then
    `edge.slam.pose_graph.smooth_frames`."""
    from edge.slam.pose_graph import smooth_frames

    frame_of = np.concatenate([np.full(len(o[0]), i, np.int64) for i, o in enumerate(obs)])
    z = np.concatenate([o[0] for o in obs]).reshape(-1, 2)
    z_cov = np.concatenate([o[1] for o in obs]).reshape(-1, 2, 2)
    z_col = np.concatenate([o[2] for o in obs]).astype(np.int8)
    return smooth_frames(est, odo, odo_cov, frame_of, z, z_cov, z_col, lm, lm_cov, lm_colour, every, cfg)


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
        # the back end's history: per frame the estimate, the odometry since the frame before (in
        # that frame's coordinates, with its covariance) and the observations
        self._odo = [0.0, 0.0, 0.0]
        self._last_odo: tuple[float, float, float] | None = None  # the odometry reading before (trapezoid)
        self._odo_cov = np.zeros((3, 3))
        self._hist_pose = np.zeros((256, 3))
        self._hist_odo = np.zeros((256, 3))
        self._hist_odo_cov = np.zeros((256, 3, 3))
        self._hist_obs: list[tuple] = []  # (xy, cov, colour) per frame
        self._frames = 0  # frames applied (update calls that were not refused)
        self._smooth_trigger: float | None = None  # odometer at the loop closure that asks for a smoothing
        self._revisit_odo = -math.inf  # odometer when the best particle last re-observed old landmarks
        self._smooth_odo = 0.0  # odometer at the last smoothing submitted
        self._old_hits: deque = deque()  # (odometer, old landmarks matched) of recent frames
        self._pending: dict | None = None  # a submitted smoothing: its job and what to apply it against
        self._jobs = 0  # smoothings submitted so far (the id of the last one)
        self._map_full = False  # this update dropped new landmarks for want of room
        if config.smooth:
            import edge.slam.pose_graph  # noqa: F401  (now, not in the step of the first smoothing: scipy takes 0.1 s)
        if config.smooth_apply not in ("frames", "ready"):
            from edge.errors import ConeracerError

            raise ConeracerError(f"SLAM setting smooth_apply={config.smooth_apply!r}: use frames or ready")
        self._finish_asked = False  # finish() came while a smoothing was in flight: submit once it is applied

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
        if c.smooth:  # the same motion in the last frame's coordinates, for the back end
            o = self._odo
            tl = o[2] + 0.5 * yaw_rate * dt + slip_rad
            cl, sl_ = math.cos(tl), math.sin(tl)
            o[0] += v * dt * cl
            o[1] += v * dt * sl_
            o[2] += yaw_rate * dt
            gl = np.array([[dt * cl, -dt * sl_, -0.5 * v * dt * dt * sl_],
                           [dt * sl_, dt * cl, 0.5 * v * dt * dt * cl],
                           [0.0, 0.0, dt]])
            if gyro and c.smooth_yaw_noise_share != 1.0:
                q = q.copy()
                q[2, 2] *= c.smooth_yaw_noise_share ** 2
            self._odo_cov += gl @ q @ gl.T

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
            self._update_landmarks(*obs, matched, used, slots)
            self.last_matched = matched  # (K, N): landmark per observation and particle, -1 none, -2 new
            self._normalise_and_resample()
            self._track_fix(prior, t, self.health.loop_closures > closures, (self.health.new_landmarks - new0) / c.particles)
        if c.smooth:
            self._record_for_back_end(obs, matched, best, seen_odo, closures)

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

    def _record_for_back_end(self, obs, matched, best, seen_odo, closures) -> None:
        """Whether this frame closes a loop, and the frame into the back end's history."""
        c = self.cfg
        xy, cov, colour = obs
        # back on old ground: a loop closure moved a prior, or the best particle matched landmarks it
        # last saw more than loop_closure_after_m ago (the drift was small enough to gate them)
        old = 0
        if matched is not None and c.loop_closure_after_m > 0:
            k = matched[:, best]
            old = int((self.odo_m - seen_odo[k[k >= 0]] > c.loop_closure_after_m).sum())
        # old landmarks matched over the last smooth_after_m driven (they come into view one or two a frame)
        if old:
            self._old_hits.append((self.odo_m, old))
        while self._old_hits and self.odo_m - self._old_hits[0][0] > c.smooth_after_m:
            self._old_hits.popleft()
        closed = self.health.loop_closures > closures or sum(h[1] for h in self._old_hits) >= c.loop_closure_min_obs
        # a loop is closed when the car comes back after exploring: not while it drives on ground it
        # keeps re-observing (lap 2 on: every cone ahead was last seen a lap ago)
        back = closed and self.odo_m - self._revisit_odo > c.smooth_min_gap_m
        if closed:
            self._revisit_odo = self.odo_m
        self._back_end(xy, cov, colour, back, self.odo_m - self._revisit_odo > c.smooth_min_gap_m)

    def _merge_twins_reference(self, rows, best, cand, d2, slots, avail, merged) -> np.ndarray:
        """The kernel's twin merge for the numpy path: for the particles `rows` whose best candidate
        (column `best` of `cand`) matched, every other candidate inside the gate that is one point with
        the current winner by their covariances is merged (the one seen fewer times is dropped).
        Returns the winning candidate column per row."""
        c = self.cfg
        win = best.copy()
        if c.merge_chi2 <= 0.0:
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
            m = ok & (md2 < c.merge_chi2) & ((cw == cb) | (cw == UNKNOWN) | (cb == UNKNOWN))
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
        c = self.cfg
        if c.loop_closure_after_m <= 0.0 or kk == 0 or len(slots) == 0:
            return
        old = (self.active[:, slots] & (self.odo_m - self.lm_odo[:, slots] > c.loop_closure_after_m)).any(axis=1)
        if not old.any():
            return
        fn = closure_correction_py
        ns, nobs = len(slots), len(xy)
        e2, cand, cande = np.empty(ns), np.empty(max(kk, 1), np.int64), np.empty(max(kk, 1))
        sg, hz, hl, hc, corr = np.empty((3, 3)), np.empty((nobs, 2)), np.empty((nobs, 2)), np.empty(nobs, np.int64), np.zeros(3)
        col8 = colour.astype(np.int8)
        for i in np.flatnonzero(old):
            act = self.active[i, slots] & (self.odo_m - self.lm_odo[i, slots] > c.loop_closure_after_m)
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
        if self.t is not None:
            self.lm_last[used] = self.t
        self.lm_odo[used] = self.odo_m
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

    # -- the back end (edge/slam/pose_graph.py) ------------------------------------------------
    def _back_end(self, xy, cov, colour, closed: bool, exploring: bool) -> None:
        """Record the frame; after a loop closure, and while exploring every smooth_every_m, submit
        a smoothing of the whole history; apply a submitted one when its frame comes."""
        c = self.cfg
        n = len(self._hist_obs)
        if self._pending is None and n >= c.smooth_max_frames + max(1, c.smooth_max_frames // 4):
            drop = n - c.smooth_max_frames + 1  # forget the oldest (never while a job holds the history)
            for h in (self._hist_pose, self._hist_odo, self._hist_odo_cov):
                h[: n - drop] = h[drop:n]
            del self._hist_obs[:drop]
            n -= drop
        if n == len(self._hist_pose):
            grow = max(64, n)
            self._hist_pose = np.concatenate([self._hist_pose, np.zeros((grow, 3))])
            self._hist_odo = np.concatenate([self._hist_odo, np.zeros((grow, 3))])
            self._hist_odo_cov = np.concatenate([self._hist_odo_cov, np.zeros((grow, 3, 3))])
        self._hist_pose[n] = self.estimate()[0]
        self._hist_odo[n] = self._odo
        self._hist_odo_cov[n] = self._odo_cov
        self._hist_obs.append((xy, cov, colour))
        self._odo, self._odo_cov = [0.0, 0.0, 0.0], np.zeros((3, 3))
        self._frames += 1
        if self._pending is not None and self._due(self._pending):
            self._apply_smoothing(self._pending)
            self._pending = None
        if self._finish_asked and self._pending is None:
            self._finish_asked = False
            self._submit_smoothing()
            return
        if closed and self._smooth_trigger is None:
            self._smooth_trigger = self.odo_m
        if self._pending is not None:
            return
        # the whole (bounded) history each time: a window held at its first pose lets the landmarks
        # seen before it slide, and a path jump near its end (a loop closure's) is undone
        if self._smooth_trigger is not None and self.odo_m >= self._smooth_trigger + c.smooth_after_m:
            self._smooth_trigger = None
            self._submit_smoothing()
        elif exploring and c.smooth_every_m > 0 and self.odo_m - self._smooth_odo >= c.smooth_every_m:
            self._submit_smoothing()

    def finish(self, wait: bool = False) -> bool:
        """The drive is over: one more solve of the whole history, so the map the car ends with (and
        logs) has every observation of the drive behind it, not only those up to the last loop
        closure. It is applied like any other (a later frame, or refused by the same tests); one in
        flight is applied first. wait=True (offline tools) applies it now. Returns False where there
        is nothing to smooth (smooth off, no frames)."""
        if not self.cfg.smooth or not self._hist_obs:
            return False
        if self._pending is None:
            self._submit_smoothing()
        else:
            self._finish_asked = True
        if wait:
            self.settle()
        return True

    def settle(self) -> None:
        """Wait for the smoothing in flight (and a finish asked behind it) and apply it now: at the
        end of a drive, so nothing is left running in the process's one worker for the next drive
        to wait behind (a lock-step HIL would count that wait as the AI not answering)."""
        while self._pending is not None:
            p, self._pending = self._pending, None
            self._apply_smoothing(p)
            if self._finish_asked:
                self._finish_asked = False
                self._submit_smoothing()

    def _due(self, p: dict) -> bool:
        """The pending solve is to be applied at this frame."""
        if self.cfg.smooth_apply == "ready":
            return p["ready"] and self._frames > p["submitted_at"]
        return self._frames >= p["apply_at"]

    def pending_job(self) -> int | None:
        """The id of the solve in flight, or None."""
        return None if self._pending is None else self._pending["id"]

    def poll_ready(self) -> int | None:
        """The adapter's question, never blocking: the id of a solve in flight that has finished and is
        not yet reported (then report it with mark_ready), else None."""
        p = self._pending
        if p is None or p["ready"] or not p["job"].done():
            return None
        return p["id"]

    def mark_ready(self, job: int) -> bool:
        """The adapter saw solve `job` finish: in "ready" mode it is applied at the next frame. False
        when no such solve is in flight (a stale report, counted by the caller)."""
        p = self._pending
        if p is None or p["id"] != job:
            return False
        p["ready"] = True
        return True

    def wait_due(self) -> None:
        """For a harness whose world waits (lock-step, replay, the deterministic loop): before handing
        the next frame, wait until a solve that frame will apply has finished, so that the wait is the
        harness's and the frame's own step does not block."""
        p = self._pending
        if p is None:
            return
        if self.cfg.smooth_apply == "ready" and not p["ready"]:
            return
        if self.cfg.smooth_apply == "frames" and self._frames + 1 < p["apply_at"]:
            return
        try:
            p["job"].result()
        except Exception:  # noqa: BLE001 - a failed solve is refused when applied
            pass

    def _submit_smoothing(self) -> None:
        """Smooth the history (its first frame held where it is) in the worker."""
        from edge.slam.pose_graph import SmootherConfig

        c = self.cfg
        n = len(self._hist_obs)
        self._smooth_odo = self.odo_m
        i = int(np.argmax(self.logw))
        slots = np.flatnonzero(self.active[i])
        lm = self.lm[i, slots].copy()
        # copies of everything the job reads (the frames' observation arrays are never written again)
        args = (self._hist_pose[:n].copy(), self._hist_odo[:n].copy(), self._hist_odo_cov[:n].copy(),
                list(self._hist_obs), lm, self.lm_cov[i, slots].copy(), self.lm_colour[i, slots].copy(),
                c.smooth_keyframe_every,
                SmootherConfig(assoc_radius_m=c.smooth_assoc_radius_m, twin_radius_m=c.smooth_twin_radius_m))
        if c.smooth_threaded:
            job = _executor().submit(_smooth_job, *args)
        else:
            from concurrent.futures import Future

            job = Future()
            try:
                job.set_result(_smooth_job(*args))
            except Exception as e:  # noqa: BLE001 - as a worker's failure: refused when applied
                job.set_exception(e)
        delay = c.smooth_apply_frames + int(c.smooth_apply_per_frame * n)
        self._jobs += 1
        self._pending = {"job": job, "apply_at": self._frames + delay, "frames": n, "id": self._jobs,
                         "submitted_at": self._frames, "ready": False, "est": args[0][-1], "slots": slots, "lm": lm}

    def _apply_smoothing(self, p: dict) -> None:
        """Move the map and the particles onto the smoothed solution. The car has driven on since
        the job's last frame; what changed since rides along rigidly."""
        c = self.cfg
        try:
            frame_poses, res = p["job"].result()
        except Exception:  # noqa: BLE001 - a failed solve leaves the filter as it is
            self.health.smoothings_refused += 1
            return
        new_k, est_k = frame_poses[-1], p["est"]
        # the rigid correction at the job's last frame: filter estimate -> smoothed pose
        dth = float((new_k[2] - est_k[2] + np.pi) % (2 * np.pi) - np.pi)
        cr, sr = math.cos(dth), math.sin(dth)
        rot = np.array([[cr, -sr], [sr, cr]])
        shift = new_k[:2] - rot @ est_k[:2]
        ok = (np.all(np.isfinite(frame_poses)) and np.all(np.isfinite(res.landmarks)) and res.cost_after < res.cost_before
              # never a correction of the car beyond twice what the closure search lets drift explain
              and math.hypot(*(new_k[:2] - est_k[:2])) <= 2.0 * c.drift_max_pos_m
              and abs(dth) <= 2.0 * c.drift_max_heading_rad)
        if not ok:
            self.health.smoothings_refused += 1
            return
        i = int(np.argmax(self.logw))
        new_lm = self.lm[i] @ rot.T + shift  # landmarks new since the job ride along with the car
        slots, old = p["slots"], p["lm"]
        same = self.active[i, slots] & (np.hypot(*(self.lm[i, slots] - old).T) < c.smooth_assoc_radius_m)
        new_lm[slots[same]] = self.lm[i, slots[same]]  # the job's landmarks that nothing constrained stay put
        keep = same & res.observed
        s = slots[keep]
        new_lm[s] = res.landmarks[keep] + (self.lm[i, s] - old[keep])  # the smoothed place, plus any update since
        # a twin (one cone mapped twice, its observations given to the other in the graph) goes; the
        # landmark it joined takes its count and its last sighting
        twin = same & (res.merged_into >= 0) & same[res.merged_into.clip(0)]  # both still as the job saw them
        gone, into = slots[twin], slots[res.merged_into[twin]]
        seen, last, odo = self.lm_seen[i].copy(), self.lm_last[i].copy(), self.lm_odo[i].copy()
        np.add.at(seen, into, seen[gone])
        np.maximum.at(last, into, last[gone])
        np.maximum.at(odo, into, odo[gone])
        active = self.active[i].copy()
        active[gone] = False
        lm_cov = rot @ self.lm_cov[i] @ rot.T
        # every particle takes the smoothed map (into its own storage) and the rigid correction of its pose
        for arr, val in ((self.lm, new_lm), (self.lm_cov, lm_cov), (self.lm_colour, self.lm_colour[i].copy()),
                         (self.lm_seen, seen), (self.lm_exist, self.lm_exist[i].copy()),
                         (self.active, active), (self.lm_last, last), (self.lm_odo, odo)):
            arr[:] = val
        self.pose[:, :2] = self.pose[:, :2] @ rot.T + shift
        self.pose[:, 2] = (self.pose[:, 2] + dth + np.pi) % (2 * np.pi) - np.pi
        self.logw = np.zeros(c.particles)
        # the history follows the smoothed path (the frames since by the same rigid correction)
        n, h = p["frames"], self._hist_pose
        h[:n] = frame_poses
        m = len(self._hist_obs)
        h[n:m, :2] = h[n:m, :2] @ rot.T + shift
        h[n:m, 2] = (h[n:m, 2] + dth + np.pi) % (2 * np.pi) - np.pi
        self.health.smoothings += 1
        self.health.merged_landmarks += int(len(gone))

    # -- outputs ---------------------------------------------------------------------------
    def history(self) -> dict:
        """The back end's record of the drive (copies): per applied frame its pose (as last smoothed),
        the odometry since the frame before with its covariance (`odo[0]`: since the start), and the
        observations it used (xy, cov, colour); `forgotten`: frames dropped off its front
        (`smooth_max_frames`). Only kept with `smooth` on."""
        if not self.cfg.smooth:
            from edge.errors import ConeracerError

            raise ConeracerError("FastSlam.history: the history is kept only with smooth=True")
        n = len(self._hist_obs)
        return {"poses": self._hist_pose[:n].copy(), "odo": self._hist_odo[:n].copy(), "odo_cov": self._hist_odo_cov[:n].copy(),
                "obs": [(xy.copy(), cov.copy(), col.copy()) for xy, cov, col in self._hist_obs],
                "forgotten": self._frames - n}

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
