"""How closely a boundary/4 model follows the planner's suggestion it is given, and what the planner
itself laps when it is driven the way the network's actions are.

    python -m training.follow_check --model models/rc-1-10.onnx --tracks ../shared/tracks/FSG.yaml generated:hard:1
    python -m training.follow_check --rounded-planner --tracks ../shared/tracks

Each track is driven once in the deterministic HIL loop (`hil/edge_loop.py`: the car's core with its
SLAM), like `coneracer eval`. With `--model`, every decision the network takes while the car moves
(over 0.3 m/s) is compared with the planner's steering in its own observation: the share of
decisions whose steering column is the table's nearest to the planner's, and the median and 90th
percentile of |chosen - planner| (rad). With `--rounded-planner`, the driver is the car's pure
pursuit rounded to the action table and held 50 ms, as a model's actions are; it prints the laps
(what a network that read the suggestion perfectly could lap).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from edge.errors import ConeracerError
from edge.policy.runner import Decision, OnnxPolicy, PurePursuitPolicy
from edge.profile import load_profile


class RoundedPlanner(PurePursuitPolicy):
    """The car's pure pursuit, its command rounded to the nearest action of the table and held for
    `period_s` (`ActionTable.nearest`, as the env's demonstrations are rounded)."""

    name = "rounded-planner"

    def __init__(self, profile, period_s: float = 0.05):
        from edge.policy.actions import ActionTable

        super().__init__(profile)
        self.table = ActionTable.for_profile(profile)
        self.period = period_s
        self._steer_max = profile.steering.max_rad
        self._held = None

    def reset(self) -> None:
        super().reset()
        self._held = None

    def decide(self, v) -> Decision:
        if self._held is not None and v.t is not None and 0.0 <= v.t - self._held[0] < self.period - 1e-6:
            return self._held[1]
        d = super().decide(v)
        k = self.table.nearest(d.steer_rad, d.accel_mps2, self._steer_max)
        out = Decision(*self.table[k], k, d.info)
        if v.t is not None:
            self._held = (v.t, out)
        return out


def follow(model: str, track, profile, seed: int = 0) -> dict:
    """Drive `track` with the model; per moving decision, the chosen steering against the planner's."""
    from hil.edge_loop import run_edge_direct

    pol = OnnxPolicy(model, profile)
    if not pol.encoder.needs_hint:
        raise ConeracerError(f"model {model}: encoder {pol.encoder.name} carries no planner suggestion (boundary/4 does)")
    rows = []
    q0 = pol.q

    def q(obs):
        out = q0(obs)
        # the encoder's last five: speed / v_max, yaw rate, steer, planner steer / steer_max, planner v / v_max
        rows.append((float(obs[-5]) * profile.max_speed_mps, float(obs[-2]) * profile.steering.max_rad, int(np.argmax(out))))
        return out

    pol.q = q
    r = run_edge_direct(track, profile, pol, laps=1, seed=seed).result
    a = np.array(rows, float).reshape(-1, 3)
    moving = a[:, 0] > 0.3
    chosen = pol.table.steer_rad[a[:, 2].astype(int)]
    columns = np.unique(pol.table.steer_rad)
    nearest = columns[np.argmin(np.abs(columns[None, :] - a[:, 1][:, None]), axis=1)]
    diff = np.abs(chosen - a[:, 1])[moving]
    return {"track": track.name, "laps_completed": r["laps_completed"], "decisions": int(moving.sum()),
            "same_column": int((chosen == nearest)[moving].sum()), "diff_rad": diff.tolist()}


def main(argv=None) -> int:
    """`python -m training.follow_check`."""
    from hil.edge_loop import run_edge_direct
    from training.evaluate import resolve_tracks

    p = argparse.ArgumentParser(prog="python -m training.follow_check", description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--model", help="a boundary/4 ONNX model")
    g.add_argument("--rounded-planner", action="store_true", help="drive the planner rounded to the table, held 50 ms")
    p.add_argument("--tracks", nargs="+", required=True, help="track files, folders or generated:KIND:N, as for eval")
    p.add_argument("--profile", default="rc-1-10")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    try:
        profile = load_profile(a.profile)
        tracks, _, skipped = resolve_tracks(a.tracks, profile)
        per = []
        for t in tracks:
            if a.rounded_planner:
                r = run_edge_direct(t, profile, RoundedPlanner(profile), laps=1, seed=a.seed).result
                per.append({"track": t.name, "laps_completed": r["laps_completed"], "dnf_reason": r["dnf_reason"]})
            else:
                per.append(follow(a.model, t, profile, a.seed))
    except ConeracerError as e:
        print(f"follow_check: {e}")
        return 2
    out = {"tracks": len(per), "lapped": sum(r["laps_completed"] >= 1 for r in per), "skipped": skipped}
    if not a.rounded_planner:
        diff = np.concatenate([r.pop("diff_rad") for r in per]) if per else np.zeros(0)
        n = sum(r["decisions"] for r in per)
        out.update(decisions=n, same_column=round(sum(r["same_column"] for r in per) / max(n, 1), 4),
                   median_diff_rad=round(float(np.median(diff)), 4) if len(diff) else None,
                   p90_diff_rad=round(float(np.percentile(diff, 90)), 4) if len(diff) else None)
    out["per_track"] = per
    if a.json:
        print(json.dumps(out))
    else:
        for r in per:
            print(r)
        print({k: v for k, v in out.items() if k != "per_track"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
