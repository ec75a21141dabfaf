"""`coneracer train`: the trainer's command (export and eval register from their own modules).

torch is imported only when a command runs, so `coneracer --help` works on the car's install;
without the `train` extra these commands say how to get it.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from edge.errors import ConeracerError


def need_torch(cmd: str) -> None:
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
    p = sub.add_parser("train", help="train the Q-network (DQN) in the simulated world",
                       description="DQN on generated tracks with the car's own encoder and action table; "
                                   "metrics and checkpoints under --out. Ctrl-C saves a checkpoint.")
    p.add_argument("--config", default="default", help="a TOML file or a shipped config name (default, seed-report, circle)")
    p.add_argument("--out", required=True, help="run folder (runs/NAME)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--init", default=None, metavar="RUN",
                   help="start from another run's network (a run folder or checkpoint.pt): fine-tuning")
    p.add_argument("--steps", type=int, default=None, help="override total_steps")
    p.add_argument("--seed", type=int, default=None, help="override seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value (TOML syntax; a bare word is a string), e.g. --set env.encoder=bitmap --set lr=0.001")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when torch sees a GPU)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (CI logs)")
    p.set_defaults(func=cmd_train)


def cmd_train(args) -> int:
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
