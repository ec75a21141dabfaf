"""Compare training runs: each checkpoint's greedy policy in its own training env, on unseen tracks.

    python -m training.compare runs/A runs/B ... [--tracks 20] [--json]

For the table in docs/results/training.md (encoders, configs). Each run's network drives one lap from the start line
of the hard generator's seeds 0..N-1 (never drawn in training) in the training environment of its
own config (oracle map, its own encoder and reward), greedy. This is the quick comparison: it
needs no export (a seed-report network's Q-values run into the thousands, beyond float32 export
parity) and no SLAM; `coneracer eval` is the verdict on the car.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from training.dqn import QNet
from training.env import ConeRacerEnv
from training.train import load_checkpoint


def greedy_laps(run: str | Path, n_tracks: int = 20) -> dict:
    """A run's greedy policy on generated tracks: completion and lap times."""
    from hil.generate import generate

    ck = load_checkpoint(Path(run) / "checkpoint.pt" if Path(run).is_dir() else run)
    net = QNet.from_spec(ck["learner"]["spec"])
    net.load_state_dict(ck["learner"]["q"])
    net.eval()
    env = ConeRacerEnv(ck["config"]["env"])
    done, times, off, cones = 0, [], 0, 0
    t0 = time.perf_counter()
    for s in range(n_tracks):
        obs, _ = env.reset(seed=s, options={"track": generate("hard", s).scaled(env.scale)})
        while True:
            with torch.no_grad():
                a = int(net(torch.as_tensor(obs[None])).argmax())
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        r = info["episode_result"]
        done += r["laps_completed"] >= 1
        times += r["lap_times_s"]
        off += r["off_track"]
        cones += r["cones_hit"]
    wall = None
    res = Path(run) / "result.json"
    if res.is_file():
        wall = json.loads(res.read_text()).get("total_wall_s")
    return {"run": str(run), "config": ck["config"]["name"], "encoder": env.encoder.name, "steps": int(ck["step"]),
            "train_wall_s": wall, "tracks": n_tracks, "completion_rate": round(done / n_tracks, 3),
            "mean_lap_time_s": round(float(np.mean(times)), 3) if times else None, "off_track": off, "cones_hit": cones,
            "eval_wall_s": round(time.perf_counter() - t0, 1)}


def main() -> None:
    """`python -m training.compare RUN...`."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--tracks", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = [greedy_laps(r, args.tracks) for r in args.runs]
    if args.json:
        print(json.dumps(rows))
        return
    print("| run | config | encoder | steps | training wall s | laps completed | mean lap s | off-track | cones |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {Path(r['run']).name} | {r['config']} | {r['encoder']} | {r['steps']} | {r['train_wall_s']} | "
              f"{round(r['completion_rate'] * r['tracks'])}/{r['tracks']} | {r['mean_lap_time_s']} | {r['off_track']} | {r['cones_hit']} |")


if __name__ == "__main__":
    main()
