"""Benchmark: training throughput, the environment alone and with the learner.

Three figures on one core, each the median of `--repeats` timed blocks after a warm-up:
- env steps/s: the training env (training/env.py) under random actions, resets included;
- env+learner steps/s: the full training loop (training/train.py) with the `default` config's
  network and update rate, demonstrations off, past `learning_starts`;
- env steps/s under the speed envelope (the `default` config's: each step also runs the car's
  planner on the map), beside the same env without it;
- the baseline: the same environment stepping the HIL world the way the closed-loop simulator
  does (one world step per 10 ms with wheel sensors), to show what the one-call vehicle step buys.

    python bench/train.py [--steps 2000] [--repeats 3] [--json]
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)
import argparse
import json
import statistics
import tempfile
import time

import numpy as np


def env_rate(steps: int, world_steps: bool = False, envelope: float = 0.0) -> float:
    from hil.vehicle import Command
    from training.env import ConeRacerEnv

    env = ConeRacerEnv({"tracks": "hard", "track_pool": 20, "speed_envelope": envelope})
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    if world_steps:  # the baseline: one World.step per 10 ms, as the HIL's closed loop runs
        def step(a):
            steer, accel = env.table[a]
            w = env.world
            for _ in range(env.n_sub):
                torque, brake = w.vehicle.accel_to_command(np.array([accel]), w.state.vx.copy())
                w.step(Command(steer_rad=np.array([steer]), torque_nm=torque, brake=brake, ebs=np.array([False])))
            env.t = w.t
            env._observe_cones()
            obs = env._obs()
            done = bool(w.race.race.off[0] or w.done[0])
            return obs, 0.0, done, False, {}
    else:
        step = env.step
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = step(int(rng.integers(env.action_space.n)))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def learner_rate(steps: int) -> float:
    from training.cli import config_path
    from training.dqn import DqnConfig
    from training.train import Trainer

    cfg = DqnConfig.load(config_path("default"))
    cfg.demo_steps, cfg.pretrain_updates, cfg.learning_starts = 0, 0, 200
    cfg.env = {**cfg.env, "track_pool": 20}
    with tempfile.TemporaryDirectory() as d:
        cfg.total_steps = 400
        tr = Trainer(cfg, d, progress=False)
        tr.run()  # warm-up: past learning_starts
        tr.cfg.total_steps = 400 + steps
        t0 = time.perf_counter()
        tr.run()
        return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    env_rate(200)  # warm-up (numba compiles, track pool)
    env = statistics.median(env_rate(args.steps) for _ in range(args.repeats))
    env_env = statistics.median(env_rate(args.steps, envelope=0.35) for _ in range(args.repeats))
    base = statistics.median(env_rate(args.steps // 4, world_steps=True) for _ in range(args.repeats))
    both = statistics.median(learner_rate(args.steps) for _ in range(args.repeats))
    res = {"env_steps_per_s": round(env, 1), "env_envelope_steps_per_s": round(env_env, 1),
           "env_learner_steps_per_s": round(both, 1),
           "baseline_world_steps_env_steps_per_s": round(base, 1), "env_speedup_vs_baseline": round(env / base, 2),
           "decision_period_s": 0.05}
    if args.json:
        print(json.dumps(res))
        return
    print(f"env alone:          {env:8.0f} steps/s  (one step = one 50 ms decision)")
    print(f"env + envelope:     {env_env:8.0f} steps/s  (the speed envelope at 0.35: {env / env_env:.2f}x the cost)")
    print(f"env + learner:      {both:8.0f} steps/s  (default config: update every 2 steps, batch 128)")
    print(f"baseline env:       {base:8.0f} steps/s  (World.step every 10 ms)  -> env is {env / base:.1f}x")


if __name__ == "__main__":
    main()
