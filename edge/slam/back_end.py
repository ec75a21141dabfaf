"""FastSLAM's back end: the history of the drive and when a pose-graph solve of it runs and lands.

The filter hands the back end every frame it applied (`record`): the estimate, the odometry since
the frame before (in that frame's coordinates, with its covariance, accumulated by `add_motion`)
and the observations. Once the car is back on old ground (a loop closure) and has driven
`smooth_after_m` further, and every `smooth_every_m` while exploring, the whole (bounded) history
is solved by `edge.slam.pose_graph.smooth_frames` in a worker thread. The result is applied a
number of frames later that depends on the history's length only (`smooth_apply = "frames"`), or
at the first frame after the adapter reported it finished (`"ready"`, a logged input), so that a
replay applies it at the same frame; the filter's step never waits on the worker. Applying moves
every particle onto the smoothed map with the rigid correction of its pose.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

_EXECUTOR = None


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


class BackEnd:
    """The back end of one FastSlam: its history, the solve in flight, when to submit and apply."""

    def __init__(self, slam):
        self.slam = slam
        self.cfg = slam.cfg
        self.odo = [0.0, 0.0, 0.0]  # the motion since the last frame, in that frame's coordinates
        self.odo_cov = np.zeros((3, 3))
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
        self._finish_asked = False  # finish() came while a smoothing was in flight: submit once it is applied
        self._twin_radius: float | None = None  # the next solve merges twins this near (finish's setting)

    @property
    def finishing(self) -> bool:
        """A finish asked while a solve was in flight: its solve is still to be submitted."""
        return self._finish_asked

    def add_motion(self, v: float, yaw_rate: float, dt: float, slip_rad: float, q: np.ndarray, gyro: bool) -> None:
        """The filter's motion step, in the last frame's coordinates with its covariance; a gyro's
        yaw rate (bias learnt) takes `smooth_yaw_noise_share` of the filter's yaw noise."""
        c = self.cfg
        o = self.odo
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
        self.odo_cov += gl @ q @ gl.T

    def record(self, obs, matched, best, seen_odo, closures) -> None:
        """The frame the filter just applied (its observations `obs`, `matched` per particle; `best`,
        `seen_odo` and `closures`: the best particle, its landmarks' odometer readings and the loop
        closures counted before it): whether it closes a loop, then into the history."""
        f = self.slam
        c = self.cfg
        xy, cov, colour = obs
        # back on old ground: a loop closure moved a prior, or the best particle matched landmarks it
        # last saw more than loop_closure_after_m ago (the drift was small enough to gate them)
        old = 0
        if matched is not None and c.loop_closure_after_m > 0:
            k = matched[:, best]
            old = int((f.odo_m - seen_odo[k[k >= 0]] > c.loop_closure_after_m).sum())
        # old landmarks matched over the last smooth_after_m driven (they come into view one or two a frame)
        if old:
            self._old_hits.append((f.odo_m, old))
        while self._old_hits and f.odo_m - self._old_hits[0][0] > c.smooth_after_m:
            self._old_hits.popleft()
        closed = f.health.loop_closures > closures or sum(h[1] for h in self._old_hits) >= c.loop_closure_min_obs
        # a loop is closed when the car comes back after exploring: not while it drives on ground it
        # keeps re-observing (lap 2 on: every cone ahead was last seen a lap ago)
        back = closed and f.odo_m - self._revisit_odo > c.smooth_min_gap_m
        if closed:
            self._revisit_odo = f.odo_m
        self._schedule(xy, cov, colour, back, f.odo_m - self._revisit_odo > c.smooth_min_gap_m)

    def _schedule(self, xy, cov, colour, closed: bool, exploring: bool) -> None:
        """Record the frame; after a loop closure, and while exploring every smooth_every_m, submit
        a smoothing of the whole history; apply a submitted one when its frame comes."""
        f = self.slam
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
        self._hist_pose[n] = f.estimate()[0]
        self._hist_odo[n] = self.odo
        self._hist_odo_cov[n] = self.odo_cov
        self._hist_obs.append((xy, cov, colour))
        self.odo, self.odo_cov = [0.0, 0.0, 0.0], np.zeros((3, 3))
        self._frames += 1
        if self._pending is not None and self._due(self._pending):
            self._apply(self._pending)
            self._pending = None
        if self._finish_asked and self._pending is None:
            self._finish_asked = False
            self._submit()
            return
        if closed and self._smooth_trigger is None:
            self._smooth_trigger = f.odo_m
        if self._pending is not None:
            return
        # the whole (bounded) history each time: a window held at its first pose lets the landmarks
        # seen before it slide, and a path jump near its end (a loop closure's) is undone
        if self._smooth_trigger is not None and f.odo_m >= self._smooth_trigger + c.smooth_after_m:
            self._smooth_trigger = None
            self._submit()
        elif exploring and c.smooth_every_m > 0 and f.odo_m - self._smooth_odo >= c.smooth_every_m:
            self._submit()

    def finish(self, wait: bool = False, twin_radius_m: float | None = None) -> bool:
        """The drive is over: one more solve of the whole history, so the map the car ends with (and
        logs) has every observation of the drive behind it, not only those up to the last loop
        closure. It is applied like any other (a later frame, or refused by the same tests); one in
        flight is applied first. wait=True (offline tools) applies it now. Returns False where there
        is nothing to smooth (smooth off, no frames). `twin_radius_m`: that solve merges the twins
        this near (pose_graph.merge_twins), whatever `smooth_twin_radius_m` is."""
        if not self.cfg.smooth or not self._hist_obs:
            return False
        if twin_radius_m is not None:
            self._twin_radius = twin_radius_m
        if self._pending is None:
            self._submit()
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
            self._apply(p)
            if self._finish_asked:
                self._finish_asked = False
                self._submit()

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

    def _submit(self) -> None:
        """Smooth the history (its first frame held where it is) in the worker."""
        from edge.slam.pose_graph import SmootherConfig

        f = self.slam
        c = self.cfg
        n = len(self._hist_obs)
        twin_r, self._twin_radius = (c.smooth_twin_radius_m if self._twin_radius is None else self._twin_radius), None
        self._smooth_odo = f.odo_m
        i = int(np.argmax(f.logw))
        slots = np.flatnonzero(f.active[i])
        lm = f.lm[i, slots].copy()
        # copies of everything the job reads (the frames' observation arrays are never written again)
        args = (self._hist_pose[:n].copy(), self._hist_odo[:n].copy(), self._hist_odo_cov[:n].copy(),
                list(self._hist_obs), lm, f.lm_cov[i, slots].copy(), f.lm_colour[i, slots].copy(),
                c.smooth_keyframe_every,
                SmootherConfig(assoc_radius_m=c.smooth_assoc_radius_m, twin_radius_m=twin_r))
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

    def _apply(self, p: dict) -> None:
        """Move the map and the particles onto the smoothed solution. The car has driven on since
        the job's last frame; what changed since rides along rigidly."""
        f = self.slam
        c = self.cfg
        try:
            frame_poses, res = p["job"].result()
        except Exception:  # noqa: BLE001 - a failed solve leaves the filter as it is
            f.health.smoothings_refused += 1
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
            f.health.smoothings_refused += 1
            return
        i = int(np.argmax(f.logw))
        new_lm = f.lm[i] @ rot.T + shift  # landmarks new since the job ride along with the car
        slots, old = p["slots"], p["lm"]
        same = f.active[i, slots] & (np.hypot(*(f.lm[i, slots] - old).T) < c.smooth_assoc_radius_m)
        new_lm[slots[same]] = f.lm[i, slots[same]]  # the job's landmarks that nothing constrained stay put
        keep = same & res.observed
        s = slots[keep]
        new_lm[s] = res.landmarks[keep] + (f.lm[i, s] - old[keep])  # the smoothed place, plus any update since
        # a twin (one cone mapped twice, its observations given to the other in the graph) goes; the
        # landmark it joined takes its count and its last sighting
        twin = same & (res.merged_into >= 0) & same[res.merged_into.clip(0)]  # both still as the job saw them
        gone, into = slots[twin], slots[res.merged_into[twin]]
        seen, last, odo = f.lm_seen[i].copy(), f.lm_last[i].copy(), f.lm_odo[i].copy()
        np.add.at(seen, into, seen[gone])
        np.maximum.at(last, into, last[gone])
        np.maximum.at(odo, into, odo[gone])
        active = f.active[i].copy()
        active[gone] = False
        lm_cov = rot @ f.lm_cov[i] @ rot.T
        # every particle takes the smoothed map (into its own storage) and the rigid correction of its pose
        for arr, val in ((f.lm, new_lm), (f.lm_cov, lm_cov), (f.lm_colour, f.lm_colour[i].copy()),
                         (f.lm_seen, seen), (f.lm_exist, f.lm_exist[i].copy()),
                         (f.active, active), (f.lm_last, last), (f.lm_odo, odo)):
            arr[:] = val
        f.pose[:, :2] = f.pose[:, :2] @ rot.T + shift
        f.pose[:, 2] = (f.pose[:, 2] + dth + np.pi) % (2 * np.pi) - np.pi
        f.logw = np.zeros(c.particles)
        # the history follows the smoothed path (the frames since by the same rigid correction)
        n, h = p["frames"], self._hist_pose
        h[:n] = frame_poses
        m = len(self._hist_obs)
        h[n:m, :2] = h[n:m, :2] @ rot.T + shift
        h[n:m, 2] = (h[n:m, 2] + dth + np.pi) % (2 * np.pi) - np.pi
        f.health.smoothings += 1
        f.health.merged_landmarks += int(len(gone))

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
