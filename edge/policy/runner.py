"""Policies: what turns the SLAM pose and map into a steering angle and an acceleration.

- `OnnxPolicy`: the exported Q-network through onnxruntime (CPU, one intra-op thread). At load it
  checks the model against what the car would feed it and refuses a mismatch with an error naming
  both sides: the input name, shape and dtype; the output shape (one Q-value per action); and the
  metadata `encoder` (id/version), `action_table` (JSON) and `profile`; with a pinned SHA-256 it
  refuses any other file. Before it reports ready it warms up: the Q-values must be finite and the
  inference's p99 within the decision budget (default 5 ms). While driving, a non-finite Q-value or
  anything onnxruntime raises is a `PolicyFault` (the supervisor's safe stop). A model whose metadata has
  `decision_period_s` (the trainer's: each action held that long) holds each action that long on
  the car too, so it drives at the rate it was trained at. A model whose metadata names a
  `speed_envelope` (edge/planning/envelope.py) gets its acceleration capped by that envelope, as in training.
  A model on the `boundary/4` encoder is fed the car's planner's suggestion (steering and speed of
  map pursuit on the same map, edge/planning/envelope.py `hint_planner`) with its observation.
- `PurePursuitPolicy`: pure pursuit on the SLAM map (edge/planning/map_pursuit.py), the fallback and baseline.

Both answer `decide(view) -> Decision` where `view` is a `PolicyView` (pose, map, motion).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from edge.errors import ConeracerError
from edge.planning.envelope import ENVELOPE_ID, EnvelopeSpec, SpeedEnvelope, hint_planner, planner_overrides
from edge.planning.map_pursuit import MapPursuit, MapPursuitParams
from edge.policy.actions import ActionTable
from edge.policy.encoder import VERSIONS, make_encoder

INPUT_NAME = "obs"
DECISION_BUDGET_MS = 5.0  # the inference's p99 at warm-up must fit this (a 10 ms loop has other work)
OUTPUT_NAME = "q"


class PolicyError(ConeracerError):
    """A model that does not fit this car (named: what the model says, what the car expects)."""


class PolicyFault(RuntimeError):
    """The policy produced something unusable while driving (non-finite output)."""


@dataclass
class PolicyView:
    """What a policy sees each tick: SLAM's pose and map, speed, yaw rate and steering."""
    pose: np.ndarray  # (3,) x, y, yaw in the map frame
    map_xy: np.ndarray  # (M, 2)
    map_colour: np.ndarray  # (M,)
    map_seen: np.ndarray  # (M,)
    speed_mps: float
    yaw_rate_radps: float
    steer_rad: float
    map_version: int | None = None  # changes whenever the map does (SLAM's update count)
    t: float | None = None  # the core's clock (s); a model trained to hold its action uses it


@dataclass
class Decision:
    """A policy's answer: steering, acceleration, the action index and what it knew."""
    steer_rad: float
    accel_mps2: float
    action: int = -1  # index into the action table (-1: not a table policy)
    info: dict = field(default_factory=dict)


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class PurePursuitPolicy:
    """Map pursuit as a policy: the car's classical driver."""
    name = "pure-pursuit"

    def __init__(self, profile, aggressiveness: float = 0.35, planner: str = ENVELOPE_ID):
        """`planner`: an envelope id (edge/planning/envelope.py ENVELOPES) naming the planner's version; by
        default the newest (training's demonstrations use the one their envelope names)."""
        try:
            over = planner_overrides(planner)
        except ConeracerError as e:
            raise PolicyError(str(e)) from None
        self.pursuit = MapPursuit(MapPursuitParams.for_profile(profile, aggressiveness, **over))
        self.model_sha256 = None

    def reset(self) -> None:
        """Forget the planner's state (a new drive)."""
        self.pursuit = MapPursuit(self.pursuit.p)

    def decide(self, v: PolicyView) -> Decision:
        """Map pursuit's steering and acceleration on this view."""
        steer, accel, info = self.pursuit.command(v.pose, v.speed_mps, v.map_xy, v.map_colour, v.map_seen, v.map_version)
        return Decision(steer, accel, -1, info)


class OnnxPolicy:
    """A Q-network in ONNX, checked against the car before it drives; its argmax through the action table."""
    name = "onnx"

    def __init__(self, path: str | Path, profile, envelope: str | EnvelopeSpec | None = "model",
                 sha256: str | None = None, budget_ms: float = DECISION_BUDGET_MS):
        """`envelope`: "model" (the one the model's metadata names, none if it names none), None
        (none), or an `EnvelopeSpec` (an A/B of a model under an envelope it was not trained with).
        `sha256`: the only model file this car may run (its SHA-256, hex), or None for any.
        `budget_ms`: the inference's p99 at warm-up must fit it, or the model is refused."""
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise PolicyError(f"model {path}: no such file")
        self.path = path
        self.model_sha256 = file_sha256(path)
        if sha256 is not None and self.model_sha256 != sha256.strip().lower():
            raise PolicyError(f"model {path} has SHA-256 {self.model_sha256[:16]}..., the car is pinned to "
                              f"{sha256.strip().lower()[:16]}... ([policy] sha256): install the pinned model or update the pin")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own types for a corrupt file
            raise PolicyError(f"model {path}: onnxruntime cannot load it ({str(e).splitlines()[0][:200]})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        for key in ("encoder", "action_table", "profile"):
            if key not in meta:
                raise PolicyError(f"model {path}: metadata has no {key!r} (export it with `coneracer export`)")
        if meta["profile"] != profile.name:
            raise PolicyError(f"model {path} was trained for profile {meta['profile']}, the car runs {profile.name}")
        ident = meta["encoder"].split("/")[0]
        have = ", ".join(f"{ident}/{v}" for v in VERSIONS.get(ident, ())) or ", ".join(VERSIONS)
        try:
            self.encoder = make_encoder(meta["encoder"], profile)
        except ConeracerError:
            raise PolicyError(f"model expects encoder {meta['encoder']}, this car gives {have}") from None
        if meta["encoder"] != self.encoder.name:
            raise PolicyError(f"model expects encoder {meta['encoder']}, this car gives {have}")
        try:
            model_table = ActionTable.from_json(meta["action_table"])
        except (ValueError, KeyError, TypeError) as e:
            raise PolicyError(f"model {path}: action_table metadata is not valid ({e})") from None
        self.table = ActionTable.for_profile(profile)
        if not model_table.same_as(self.table):
            raise PolicyError(f"model {path}: action table of {len(model_table)} actions differs from the car's "
                              f"{len(self.table)}-action table for {profile.name}")
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        if len(ins) != 1 or ins[0].name != INPUT_NAME:
            raise PolicyError(f"model inputs {[i.name for i in ins]}, the car feeds one input {INPUT_NAME!r}")
        if ins[0].type != "tensor(float)":
            raise PolicyError(f"model input {INPUT_NAME} is {ins[0].type}, the car feeds tensor(float)")
        want = list(self.encoder.shape)
        got = list(ins[0].shape[1:])
        if [g if isinstance(g, int) else None for g in got] != want:
            raise PolicyError(f"model input shape {ins[0].shape}, encoder {self.encoder.name} gives [batch, {', '.join(map(str, want))}]")
        if len(outs) != 1 or outs[0].name != OUTPUT_NAME or outs[0].type != "tensor(float)":
            raise PolicyError(f"model outputs {[(o.name, o.type) for o in outs]}, the car reads one float output {OUTPUT_NAME!r}")
        if not isinstance(outs[0].shape[-1], int) or outs[0].shape[-1] != len(self.table):
            raise PolicyError(f"model output shape {outs[0].shape}, the action table has {len(self.table)} actions")
        self.metadata = dict(meta)
        try:
            self.period = float(meta.get("decision_period_s", 0.0))
        except ValueError:
            raise PolicyError(f"model {path}: decision_period_s metadata {meta['decision_period_s']!r} is not a number") from None
        if not (0.0 <= self.period <= 0.5):
            raise PolicyError(f"model {path}: decision_period_s {self.period} is outside 0..0.5 s")
        try:
            trained = EnvelopeSpec.from_json(meta["speed_envelope"]) if meta.get("speed_envelope") else None
        except ConeracerError as e:
            raise PolicyError(f"model {path}: {e}") from None
        # `planner` (optional, `coneracer export MODEL.onnx --planner ID`): the planner the model drives
        # under, its envelope's and its hint's, where that is not the one it was trained under
        self.planner_id = meta.get("planner") or (trained.id if trained else None)
        if meta.get("planner"):
            try:
                planner_overrides(meta["planner"])
            except ConeracerError as e:
                raise PolicyError(f"model {path}: {e}") from None
            if trained is None:
                raise PolicyError(f"model {path}: metadata names a planner but no speed_envelope to drive it with")
        if envelope == "model":
            envelope = replace(trained, id=self.planner_id) if trained else None
        self.envelope = SpeedEnvelope(profile, envelope) if envelope is not None else None
        # boundary/4 carries the suggestion of the model's planner (whatever envelope the team drives
        # it under); where the envelope is that planner they share one call a decision
        self.hinter = hint_planner(profile, self.envelope, self.planner_id) if self.encoder.needs_hint else None
        self.warm_up(budget_ms)  # before the car reports ready
        self.reset()

    def warm_up(self, budget_ms: float, runs: int = 100, rounds: int = 3) -> None:
        """Inference on a zero and on seeded random observations: every Q-value finite, and the p99 of
        `runs` inferences' CPU time (this thread's: onnxruntime runs on it with one intra-op thread, so
        other processes' load does not count) within `budget_ms`, the best of `rounds`.
        `self.inference_p99_ms` keeps the figure."""
        import time

        rng = np.random.default_rng(0)
        obs = [np.zeros(self.encoder.shape, np.float32)] + [
            rng.uniform(-1.0, 1.0, self.encoder.shape).astype(np.float32) for _ in range(7)]
        for o in obs:
            try:
                q = self.q(o)
            except PolicyFault as e:
                raise PolicyError(f"model {self.path}: warm-up inference failed ({e})") from None
            if not np.all(np.isfinite(q)):
                raise PolicyError(f"model {self.path}: warm-up gives non-finite Q-values "
                                  f"({int((~np.isfinite(q)).sum())} of {len(q)}): refusing a model that cannot drive")
        best = np.inf
        for _ in range(rounds):
            times = []
            for i in range(runs):
                t0 = time.thread_time()
                self.q(obs[i % len(obs)])
                times.append(time.thread_time() - t0)
            best = min(best, float(np.percentile(times, 99)) * 1e3)
            if best <= budget_ms:
                break
        self.inference_p99_ms = round(best, 4)
        if best > budget_ms:
            raise PolicyError(f"model {self.path}: inference p99 {best:.1f} ms is over the decision budget of "
                              f"{budget_ms:g} ms ([policy] budget_ms): a smaller model, or a larger budget if the loop allows")

    def reset(self) -> None:
        """Forget the held action and the planners' state (a new drive)."""
        self._held: tuple[float, Decision] | None = None
        if self.envelope is not None:
            self.envelope.reset()
        if self.hinter is not None and self.hinter is not self.envelope:
            self.hinter.reset()

    def q(self, obs: np.ndarray) -> np.ndarray:
        """The Q-values for one observation; anything the runtime raises is a PolicyFault."""
        try:
            return self.session.run([OUTPUT_NAME], {INPUT_NAME: obs[None, ...]})[0][0]
        except Exception as e:  # noqa: BLE001 - onnxruntime's own error types
            raise PolicyFault(f"onnxruntime failed: {type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}") from None

    def decide(self, v: PolicyView) -> Decision:
        """The network's action on this view, held for its decision period, capped by its envelope."""
        if self._held is not None and v.t is not None and self.period > 0.0:
            t0, d = self._held
            if 0.0 <= v.t - t0 < self.period - 1e-6:
                return d
        plan = self.hinter.plan(v) if self.hinter is not None else None
        obs = self.encoder.encode(v.pose, v.map_xy, v.map_colour, v.map_seen, v.speed_mps, v.yaw_rate_radps, v.steer_rad, plan)
        q = self.q(obs)
        if not np.all(np.isfinite(q)):
            raise PolicyFault(f"model returned non-finite Q-values ({int((~np.isfinite(q)).sum())} of {len(q)})")
        k = int(np.argmax(q))
        steer, accel = self.table[k]
        info = {"q_max": round(float(q[k]), 4)}
        if self.envelope is not None:
            v_ref = plan[1] if self.envelope is self.hinter else self.envelope.limit(v)
            accel = self.envelope.cap(accel, v.speed_mps, v_ref)
            info["v_ref"] = round(v_ref, 3)
        d = Decision(steer, accel, k, info)
        if v.t is not None:
            self._held = (v.t, d)
        return d


def load_policy(kind: str, profile, model: str | Path | None = None, envelope="model", sha256: str | None = None,
                budget_ms: float = DECISION_BUDGET_MS):
    """`pure-pursuit` or `onnx` (with its model, envelope, pin and budget) for a profile."""
    if kind == "pure-pursuit":
        return PurePursuitPolicy(profile)
    if kind == "onnx":
        if model is None:
            raise PolicyError("policy onnx needs a model file (--model PATH)")
        return OnnxPolicy(model, profile, envelope, sha256=sha256, budget_ms=budget_ms)
    raise PolicyError(f"unknown policy {kind!r}: use pure-pursuit or onnx")


def model_info(policy) -> dict:
    """The policy's name, model path, SHA-256 and metadata, for the log and health."""
    return {"policy": policy.name, "model": str(getattr(policy, "path", "")) or None,
            "model_sha256": policy.model_sha256, "metadata": dict(getattr(policy, "metadata", {}))}
