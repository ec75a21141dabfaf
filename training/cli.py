"""The trainer's commands: `train`, `export`, `select` and `eval` (the work is in their modules).

torch is imported only when a command runs, so `coneracer --help` works on the car's install;
without the `train` extra these commands say how to get it.
"""

from __future__ import annotations

import json
import os
import sys
from importlib import resources
from pathlib import Path

from edge.cli import count
from edge.errors import ConeracerError


def need_torch(cmd: str) -> None:
    """Refuse a training command without the training install, saying how to get it."""
    try:
        import gymnasium  # noqa: F401
        import torch  # noqa: F401
    except ImportError as e:
        raise ConeracerError(f"`coneracer {cmd}` needs the training install ({e.name} is missing): "
                             "pip install -e '.[train]'") from None


def config_path(name_or_path: str) -> Path:
    """A config file, or the name of a shipped one (default, seed-report, circle)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    shipped = resources.files("training") / "configs" / f"{name_or_path}.toml"
    if shipped.is_file():
        return Path(str(shipped))
    names = sorted(f.name[:-5] for f in (resources.files("training") / "configs").iterdir() if f.name.endswith(".toml"))
    raise ConeracerError(f"training config {name_or_path!r}: no such file, and not one of the shipped {names}")


def apply_overrides(cfg, items: list[str]):
    """`KEY=VALUE` pairs (VALUE in TOML syntax; a bare word is taken as a string) onto a config."""
    from edge.runtime.config import parse_assignment
    from training.dqn import DqnConfig

    d = cfg.as_dict()
    for item in items:
        key, value = parse_assignment(item, "--set", "env.encoder=bitmap")
        *path, last = key.split(".")
        node = d
        for part in path:
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[last] = value
    return DqnConfig.from_dict(d, "--set")


def register_train(sub) -> None:
    """`coneracer train`."""
    p = sub.add_parser("train", help="train the Q-network (DQN) in the simulated world",
                       description="DQN on generated tracks with the car's own encoder and action table; "
                                   "metrics and checkpoints under --out. Ctrl-C saves a checkpoint.")
    p.add_argument("--config", default="default", help="a TOML file or a shipped config name (default, seed-report, circle)")
    p.add_argument("--out", required=True, help="run folder (runs/NAME)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--init", default=None, metavar="RUN",
                   help="start from another run's network (a run folder or checkpoint.pt): fine-tuning")
    p.add_argument("--steps", type=count(1, 10**10), default=None, help="override total_steps")
    p.add_argument("--seed", type=count(0, 2**32 - 1), default=None, help="override seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value (TOML syntax; a bare word is a string), e.g. --set env.encoder=bitmap --set lr=0.001")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when torch sees a GPU)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (CI logs)")
    p.set_defaults(func=cmd_train)


def cmd_train(args) -> int:
    """Train (or resume, or fine-tune) a run under --out."""
    need_torch("train")
    from training.dqn import DqnConfig
    from training.train import Trainer

    if args.resume and args.init:
        raise ConeracerError("--resume and --init: use one (--resume goes on with this run's own network)")
    cfg = DqnConfig.load(config_path(args.config))
    if args.set:
        cfg = apply_overrides(cfg, args.set)
    if args.steps is not None:
        cfg.total_steps = args.steps
    if args.seed is not None:
        cfg.seed = args.seed
    tr = Trainer(cfg, args.out, device=args.device, progress=not args.no_progress)
    if args.resume:
        tr.resume()
    elif args.init:
        tr.init_from(args.init)
    res = tr.run()
    print(json.dumps(res))
    return 130 if res["interrupted"] else 0


# -- coneracer export --------------------------------------------------------------------------


def register_export(sub) -> None:
    """`coneracer export`."""
    p = sub.add_parser("export", help="a training checkpoint to the ONNX model the car runs (with a parity check)",
                       description="A training checkpoint to the ONNX model the car runs, with a parity check against torch.")
    p.add_argument("checkpoint", nargs="+", help="checkpoint.pt (or the run folder that holds it) or a snapshot; "
                                                 "several: their mean-Q ensemble, one model")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--parity", type=count(1, 10**6), default=1000, help="observations for the parity check (default 1000)")
    p.add_argument("--planner", default=None, metavar="ID",
                   help="with one exported MODEL.onnx as the input: write a copy that drives under this planner "
                        "(edge/planning/envelope.py, e.g. map-pursuit/4) instead of the one it was trained under; needs no torch")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    """Export checkpoints to ONNX with a parity check, or re-plan an exported model."""
    from training.export import PARITY_TOL, export, set_planner

    if args.planner is not None:
        if len(args.checkpoint) != 1 or not args.checkpoint[0].endswith(".onnx"):
            raise ConeracerError("--planner takes one exported model (MODEL.onnx), not checkpoints")
        res = set_planner(args.checkpoint[0], args.planner, args.out)
        print(json.dumps(res) if args.json else
              f"wrote {res['model']}: trained under {res['trained_under']}, drives under {res['planner']}")
        return 0
    need_torch("export")
    cks = [Path(c) / "checkpoint.pt" if Path(c).is_dir() else Path(c) for c in args.checkpoint]
    res = export(cks if len(cks) > 1 else cks[0], args.out, parity_n=args.parity)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"wrote {res['model']} ({res['bytes']} bytes): {res['metadata']['encoder']}, {res['metadata']['profile']}, "
              f"{res['metadata']['trained_steps']} steps")
        print(f"parity over {res['parity_observations']} observations: max |onnxruntime - torch| = {res['max_abs_diff']:.2e} "
              f"(limit {PARITY_TOL:g}), same action on {res['argmax_agreement']:.1%}")
    sys.stdout.flush()
    return 0


# -- coneracer select --------------------------------------------------------------------------


def register_select(sub) -> None:
    """`coneracer select`."""
    from training.select import DEFAULT_TRACKS

    p = sub.add_parser("select", help="export a run's best policy snapshot, ranked on validation tracks",
                       description="Pick the runs' best policy snapshot on validation tracks, and export it.")
    p.add_argument("run", nargs="+", help="run folders (runs/NAME, with their snapshots/), ranked together")
    p.add_argument("--out", required=True, help="the .onnx file to write for the chosen snapshot")
    p.add_argument("--tracks", nargs="+", default=None,
                   help=f"validation tracks (default {' '.join(DEFAULT_TRACKS)}); generated:KIND:N@FIRST takes "
                        "seeds FIRST..FIRST+N-1, below training's")
    p.add_argument("--from-step", type=count(0, 10**12), default=0, help="only snapshots at or after this step")
    p.add_argument("--ensemble", type=count(1, 100), default=1, metavar="K",
                   help="export the mean-Q ensemble of the K best snapshots (default 1: the best alone)")
    p.add_argument("--every", type=count(1, 10**6), default=1, help="every K-th snapshot, counted back from the last")
    p.add_argument("--profile", default=None, help="the profile to drive (default: the model's own)")
    p.add_argument("--seed", type=count(0, 2**32 - 1), default=0, help="the simulation's noise seed")
    p.add_argument("--jobs", type=count(1, 256), default=max(1, min(os.cpu_count() or 1, 4)), help="parallel drives")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_select)


def cmd_select(args) -> int:
    """Rank the runs' snapshots on validation tracks and export the best (or their ensemble)."""
    from training.select import report_path, select

    need_torch("select")

    def tick(r):
        print(f"  {r['run']} step {r['step']:>9}{' (earlier report)' if r.get('reused') else ''}: {r['completed']} / {r['tracks']} completed, off-track {r['off_track']}, "
              f"mean lap {r['mean_lap_time_s']} s {r['groups']}", file=sys.stderr, flush=True)

    res = select(args.run, args.out, args.tracks, profile=args.profile, from_step=args.from_step, every=args.every,
                 jobs=args.jobs, seed=args.seed, ensemble=args.ensemble, progress=tick)
    if args.json:
        print(json.dumps(res))
    else:
        best = next(r for r in res["snapshots"] if r["snapshot"] == res["chosen"])
        if res["ensemble"]:
            e = res["ensemble"]
            print(f"ensemble of the {len(e['members'])} best: {e['completed']} / {e['tracks']} validation tracks, "
                  f"mean lap {e['mean_lap_time_s']} s")
        print(f"best alone {res['chosen']} of {len(res['snapshots'])} snapshots: {best['completed']} / {best['tracks']} "
              f"validation tracks, mean lap {best['mean_lap_time_s']} s; wrote {res['model']} "
              f"(parity {res['max_abs_diff']:.2e}); table in {report_path(args.out)}")
    return 0


# -- coneracer eval ----------------------------------------------------------------------------


def register_eval(sub) -> None:
    """`coneracer eval`."""
    from training.evaluate import parse_envelope

    p = sub.add_parser("eval", help="a model through the car's own runner with SLAM in the loop, on many tracks",
                       description="A model driven through the car's own runner, SLAM in the loop, on many tracks, beside pure pursuit.")
    p.add_argument("--model", required=True, help="the ONNX model (exported with `coneracer export`)")
    p.add_argument("--tracks", nargs="+", default=["generated:hard:50"],
                   help="track files, folders, or generated:KIND:N (default generated:hard:50)")
    p.add_argument("--profile", default="rc-1-10")
    p.add_argument("--laps", type=count(1, 1000), default=1)
    p.add_argument("--seed", type=count(0, 2**32 - 1), default=0, help="the simulation's noise seed")
    p.add_argument("--jobs", type=count(1, 256), default=max(1, min(os.cpu_count() or 1, 4)), help="parallel drives")
    p.add_argument("--no-baseline", action="store_true", help="skip the pure-pursuit drives")
    p.add_argument("--envelope", default="model", type=parse_envelope,
                   help="speed envelope: model (the one the model was trained with, default), off, or an "
                        "aggressiveness such as 0.35 (an A/B under an envelope it was not trained with)")
    p.add_argument("--slam", metavar="KEY=VALUE", action="append", default=[],
                   help="a SlamConfig setting for the car's SLAM in every drive (as `coneracer slam eval --slam`)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--out", default=None, help="also write the JSON to this file")
    p.set_defaults(func=cmd_eval)


def cmd_eval(args) -> int:
    """Drive a model (and pure pursuit) on many tracks and print the comparison."""
    from training.evaluate import evaluate

    def tick(r):
        print(f"  {r['policy']:>12} {r['track']:<28} laps {r['laps_completed']} {r['lap_times_s']} off {r['off_track']} "
              f"cones {r['cones_hit']} SLAM {r['slam_pose_rmse_m']} m {r['dnf_reason'] or ''}", file=sys.stderr, flush=True)
    res = evaluate(args.model, args.tracks, args.profile, laps=args.laps, seed=args.seed, jobs=args.jobs,
                   baseline=not args.no_baseline, progress=tick, envelope=args.envelope, slam=args.slam)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    if args.json:
        print(json.dumps(res))
        return 0
    b = res.get("baseline", {})
    print(f"{res['model']} on {res['tracks']} tracks ({args.profile}, {args.laps} lap(s), SLAM in the loop)")
    print(f"  model:        completion {res['completion_rate']:.1%}, mean lap {res['mean_lap_time_s']} s, "
          f"off-track {res['off_track']}, cones hit {res['cones_hit']}, "
          f"SLAM pose RMSE median {res['median_slam_pose_rmse_m']} m")
    if b:
        print(f"  pure pursuit: completion {b['completion_rate']:.1%}, mean lap {b['mean_lap_time_s']} s, "
              f"off-track {b['off_track']}, cones hit {b['cones_hit']}, "
              f"SLAM pose RMSE median {b['median_slam_pose_rmse_m']} m")
    if len(res["groups"]) > 1:
        for spec, g in res["groups"].items():
            m, gb = g["model"], g.get("baseline")
            line = f"  {spec}: model {m['completed']} / {m['tracks']}, mean lap {m['mean_lap_time_s']} s"
            if gb:
                line += f"; pure pursuit {gb['completed']} / {gb['tracks']}, mean lap {gb['mean_lap_time_s']} s"
            print(line)
    return 0
