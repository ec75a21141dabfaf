"""How well the demonstrations can drive: the car's own pure pursuit, rounded to the action table
and held for the decision period, in the training environment.

    python -m training.expert_check [--period 0.05] [--tracks hard+tight] [--episodes 20]
                                    [--steer-steps N] [--json]

Each episode starts on the start line of a training-seed track (`reset(seed=1000 + k)`) with the
env's default oracle map and noise, and is driven by `env.expert_action()` (the pure pursuit
expert the learner's demonstrations come from) until it ends. `--steer-steps N` replaces the
profile's steering column by N evenly spaced angles (the acceleration column stays), to tell the
table's resolution from the hold. Prints laps completed out of episodes.
"""

from __future__ import annotations

import argparse
import json

import gymnasium as gym
import numpy as np

from edge.policy.actions import ActionTable
from training.env import ConeRacerEnv


def expert_laps(period: float = 0.05, tracks: str = "hard+tight", episodes: int = 20,
                steer_steps: int | None = None) -> dict:
    """How the rounded, held pure pursuit laps through the env's action table."""
    env = ConeRacerEnv(tracks=tracks, decision_period_s=period, random_start=False)
    if steer_steps:
        half = np.linspace(0.0, 1.0, steer_steps // 2 + 1)[1:]
        fracs = tuple(sorted({0.0, *half.tolist(), *(-half).tolist()}))
        env.table = ActionTable.for_profile(env.profile, steer_fracs=fracs)
        env.action_space = gym.spaces.Discrete(len(env.table))
    laps, per = 0, []
    for k in range(episodes):
        env.reset(seed=1000 + k)
        while True:
            _, _, term, trunc, info = env.step(env.expert_action())
            if term or trunc:
                break
        ok = info["laps"] >= 1
        laps += ok
        per.append({"episode": k, "lap": bool(ok), "off_track": bool(info.get("off_track"))})
    return {"period_s": env.period, "tracks": tracks, "actions": len(env.table), "episodes": episodes,
            "laps": laps, "per_episode": per}


def main(argv=None) -> int:
    """`python -m training.expert_check`."""
    p = argparse.ArgumentParser(prog="python -m training.expert_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--period", type=float, default=0.05, help="decision period, s (default 0.05)")
    p.add_argument("--tracks", default="hard+tight", help="env track kinds (default hard+tight)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steer-steps", type=int, default=None, help="evenly spaced steering angles instead of the table's")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    r = expert_laps(a.period, a.tracks, a.episodes, a.steer_steps)
    if a.json:
        print(json.dumps(r))
    else:
        print(f"expert, {r['actions']} actions held {r['period_s']:.3f} s on {r['tracks']}: "
              f"{r['laps']} / {r['episodes']} laps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
