"""The training loop: environments, epsilon-greedy acting, the replay buffer, learner updates,
metrics, checkpoints and resume.

A run directory (`--out runs/NAME`) holds:
- `config.toml`: the exact configuration (and its digest, which the exported model carries);
- `episodes.csv`: one row per finished episode (return, laps, off-track, cones hit, track);
- `metrics.csv`: every `log_every` steps (loss, mean Q, epsilon, steps/s, recent returns);
- `checkpoint.pt` and `replay.npz`: the learner (networks, optimiser, counters, generator states)
  and the buffer, written every `checkpoint_every_steps`, at the end and on Ctrl-C; `--resume`
  continues from them (the environments start fresh episodes);
- `snapshots/step-NNNNNNNNN.pt`: the policy network alone at each checkpoint (about 150 KB each),
  which `coneracer export` takes like a checkpoint and `coneracer select` ranks on validation tracks.
"""

from __future__ import annotations

import csv
import json
import math
import signal
import time
from pathlib import Path

import numpy as np
import torch

from edge.errors import ConeracerError
from training.dqn import DqnConfig, Learner, NStep, Replay
from training.env import ConeRacerEnv, EnvConfig

LOG_EVERY = 2_000


def _to_toml(d: dict) -> str:
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)
    top = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, dict)]
    subs = [f"\n[{k}]\n" + "\n".join(f"{kk} = {val(vv)}" for kk, vv in v.items()) for k, v in d.items() if isinstance(v, dict)]
    return "\n".join(top) + "\n" + "".join(subs) + "\n"


class Trainer:
    """A training run: env, learner, replay buffer, checkpoints and metrics under one folder."""

    def __init__(self, cfg: DqnConfig, out: str | Path, device: str | None = None, progress: bool = True):
        self.cfg = cfg
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        torch.set_num_threads(max(cfg.torch_threads, 1))
        if self.device == "cpu":
            torch.use_deterministic_algorithms(True)
        self.env_cfg = EnvConfig.from_dict(cfg.env)
        self.envs = [ConeRacerEnv(self.env_cfg) for _ in range(cfg.n_envs)]
        e0 = self.envs[0]
        self.obs_shape, self.n_actions = e0.observation_space.shape, int(e0.action_space.n)
        self.rng = np.random.default_rng(cfg.seed)
        self.learner = Learner(cfg, self.obs_shape, self.n_actions, self.device)
        self.buf = Replay(cfg.buffer_size, self.obs_shape, self.rng, cfg.prioritized, cfg.per_alpha)
        self.nsteps = [NStep(cfg.n_step, cfg.gamma) for _ in self.envs]
        self.step = 0
        self.episodes = 0
        self.eps = cfg.eps_start
        self.progress = progress
        self.recent: list[dict] = []
        self._stop = False
        self.init: dict | None = None  # where the network started from (`init_from`), for the record

    # -- bookkeeping ------------------------------------------------------------------------
    def meta(self) -> dict:
        e = self.envs[0]
        m = {"encoder": e.encoder.name, "profile": e.profile.name, "action_table": e.table.to_json(),
             "config_digest": self.cfg.digest(), "decision_period_s": e.period, "config_name": self.cfg.name}
        if e.envelope is not None:
            m["speed_envelope"] = e.envelope.spec.to_json()
        if self.init is not None:
            m["init_from"] = self.init
        return m

    def init_from(self, source: str | Path) -> dict:
        """Start from another run's network (fine-tuning: a trained policy on new tracks or env
        settings). Its encoder, profile, action table and network shape must be this run's; the
        optimiser, counters and buffer start fresh. Recorded in the run's `init.json` and in the
        checkpoint's metadata (the exported model carries it as `init_from`)."""
        import hashlib

        p = Path(source)
        p = p / "checkpoint.pt" if p.is_dir() else p
        ck = load_checkpoint(p)
        mine, theirs = self.meta(), ck.get("meta", {})
        for k in ("encoder", "profile", "action_table"):
            if theirs.get(k) != mine[k]:
                raise ConeracerError(f"--init {p}: its {k} is {str(theirs.get(k))[:80]!r}, this run's {str(mine[k])[:80]!r}")
        spec = ck["learner"].get("spec")
        if spec != self.learner.q.spec():
            raise ConeracerError(f"--init {p}: its network is {spec}, this config builds {self.learner.q.spec()}")
        self.learner.q.load_state_dict(ck["learner"]["q"])
        self.learner.target.load_state_dict(ck["learner"]["q"])
        self.init = {"checkpoint": str(p), "sha256": hashlib.sha256(p.read_bytes()).hexdigest(),
                     "steps": int(ck["step"]), "config_digest": theirs.get("config_digest"),
                     "config_name": theirs.get("config_name")}
        (self.out / "init.json").write_text(json.dumps(self.init, indent=1) + "\n")
        return self.init

    def save(self) -> Path:
        ck = {"learner": self.learner.state(), "step": self.step, "episodes": self.episodes, "eps": self.eps,
              "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "config": self.cfg.as_dict(),
              "meta": self.meta()}
        tmp = self.out / "checkpoint.pt.tmp"
        torch.save(ck, tmp)
        tmp.replace(self.out / "checkpoint.pt")
        # the policy alone at this step (the network and what export needs), kept: `coneracer select`
        # picks the best of them on validation tracks
        snap_dir = self.out / "snapshots"
        snap_dir.mkdir(exist_ok=True)
        snap = {"learner": {"spec": ck["learner"]["spec"], "q": ck["learner"]["q"]}, "step": self.step,
                "episodes": self.episodes, "config": ck["config"], "meta": ck["meta"], "snapshot": True}
        torch.save(snap, snap_dir / "tmp.pt")
        (snap_dir / "tmp.pt").replace(snap_dir / f"step-{self.step:09d}.pt")
        np.savez(self.out / "replay.tmp.npz", **self.buf.state())
        (self.out / "replay.tmp.npz").replace(self.out / "replay.npz")
        return self.out / "checkpoint.pt"

    def resume(self) -> None:
        p = self.out / "checkpoint.pt"
        if not p.is_file():
            raise ConeracerError(f"--resume: {p} does not exist (train into {self.out} first)")
        ck = torch.load(p, map_location=self.device, weights_only=False)
        same = lambda d: {k: v for k, v in d.items() if k != "total_steps"}  # noqa: E731 (more steps is fine)
        # a run saved before a config key existed has that key's default (the behaviour it trained with)
        if same(DqnConfig.from_dict(ck["config"], where=str(p)).as_dict()) != same(self.cfg.as_dict()):
            raise ConeracerError(f"--resume: {p} was trained with another config (digest {ck['meta']['config_digest']}, "
                                 f"this one {self.cfg.digest()})")
        self.learner.load_state(ck["learner"])
        self.step, self.episodes, self.eps = int(ck["step"]), int(ck["episodes"]), float(ck["eps"])
        self.rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        self.init = ck.get("meta", {}).get("init_from")
        rp = self.out / "replay.npz"
        if rp.is_file():
            with np.load(rp) as d:
                self.buf.load_state(d)

    def _epsilon(self) -> float:
        c = self.cfg
        if c.eps_decay_per_episode > 0:
            return self.eps
        f = min(self.step / max(c.eps_decay_steps, 1), 1.0)
        return c.eps_start + f * (c.eps_end - c.eps_start)

    def _episode_done(self, i: int, info: dict, ret: float, length: int, writer) -> None:
        res = info.get("episode_result", {})
        self.episodes += 1
        row = {"episode": self.episodes, "step": self.step, "return": round(ret, 2), "length": length,
               "laps": res.get("laps_completed", 0), "off_track": res.get("off_track", 0),
               "cones_hit": res.get("cones_hit", 0), "epsilon": round(self._epsilon(), 4),
               "track": self.envs[i].track.name}
        writer.writerow(row)
        self.recent = (self.recent + [row])[-50:]
        if self.cfg.eps_decay_per_episode > 0:
            self.eps = max(self.cfg.eps_end, self.eps * self.cfg.eps_decay_per_episode)
        if self.cfg.target_sync_episodes > 0 and self.episodes % self.cfg.target_sync_episodes == 0:
            self.learner.sync()

    # -- phases -----------------------------------------------------------------------------
    def collect_demos(self) -> int:
        """Transitions of the car's pure pursuit on the training tracks (DQfD), kept for good."""
        c = self.cfg
        env = self.envs[0]
        ns = NStep(c.n_step, c.gamma)
        obs, _ = env.reset(seed=c.seed * 7919 + 1)
        n = 0
        while n < c.demo_steps:
            a = env.expert_action()
            nobs, r, term, trunc, _ = env.step(a)
            for tr in ns.push(obs, a, r, nobs, term, term or trunc):
                self.buf.add(*tr, demo=True)
            n += 1
            obs = env.reset()[0] if (term or trunc) else nobs
        return self.buf.n_demo

    def run(self) -> dict:
        c = self.cfg
        fresh = self.step == 0
        t_all = time.perf_counter()
        demo_s = 0.0
        if fresh and c.demo_steps > 0 and self.buf.n_demo == 0:
            t0 = time.perf_counter()
            n = self.collect_demos()
            for _ in range(c.pretrain_updates):
                self.learner.update(self.buf, c.batch_size, 1.0, c.per_beta0, demo_only=True)
            self.learner.sync()
            demo_s = time.perf_counter() - t0
            print(f"demonstrations: {n} transitions, {c.pretrain_updates} pre-training updates, {demo_s:.0f} s")
        (self.out / "config.toml").write_text(f"# digest {c.digest()}\n" + _to_toml(c.as_dict()))
        ep_path, m_path = self.out / "episodes.csv", self.out / "metrics.csv"
        ep_new, m_new = not ep_path.exists() or fresh, not m_path.exists() or fresh
        ep_f = ep_path.open("w" if ep_new else "a", newline="")
        m_f = m_path.open("w" if m_new else "a", newline="")
        ep_w = csv.DictWriter(ep_f, ["episode", "step", "return", "length", "laps", "off_track", "cones_hit", "epsilon", "track"])
        m_w = csv.DictWriter(m_f, ["step", "episodes", "loss", "margin", "q", "epsilon", "steps_per_s", "mean_return_50", "mean_laps_50", "wall_s"])
        if ep_new:
            ep_w.writeheader()
        if m_new:
            m_w.writeheader()
        obs = [e.reset(seed=c.seed * 1_000_003 + self.step + i)[0] for i, e in enumerate(self.envs)]
        ret = [0.0] * len(self.envs)
        length = [0] * len(self.envs)
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=c.total_steps, initial=self.step, unit="step", dynamic_ncols=True, mininterval=1.0)
        old = signal.getsignal(signal.SIGINT)
        interrupted = False
        t_start = time.perf_counter()
        t_log, s_log = t_start, self.step
        last = {"loss": math.nan, "margin": math.nan, "q": math.nan}
        try:
            while self.step < c.total_steps:
                eps = self._epsilon()
                greedy = self.learner.act(np.stack(obs))
                for i, env in enumerate(self.envs):
                    a = int(self.rng.integers(self.n_actions)) if self.rng.random() < eps else int(greedy[i])
                    label = env.expert_action() if c.expert_weight > 0 else -1  # in the state the action was chosen in
                    nobs, r, term, trunc, info = env.step(a)
                    ret[i] += r
                    length[i] += 1
                    for tr in self.nsteps[i].push(obs[i], a, r, nobs, term, term or trunc, label):
                        self.buf.add(*tr)
                    if term or trunc:
                        self._episode_done(i, info, ret[i], length[i], ep_w)
                        ret[i], length[i] = 0.0, 0
                        nobs = env.reset()[0]
                    obs[i] = nobs
                    self.step += 1
                    if self.step >= c.learning_starts and self.step % c.train_freq == 0:
                        beta = c.per_beta0 + (1.0 - c.per_beta0) * min(self.step / c.total_steps, 1.0)
                        last = self.learner.update(self.buf, c.batch_size, c.demo_fraction if self.buf.n_demo else 0.0, beta)
                    if c.target_sync_steps > 0 and self.step % c.target_sync_steps == 0:
                        self.learner.sync()
                    if self.step % c.checkpoint_every_steps == 0:
                        self.save()
                if bar is not None:
                    bar.update(len(self.envs))
                if self.step - s_log >= LOG_EVERY:
                    now = time.perf_counter()
                    sps = (self.step - s_log) / (now - t_log)
                    t_log, s_log = now, self.step
                    rr = self.recent
                    row = {"step": self.step, "episodes": self.episodes, "loss": round(last["loss"], 5),
                           "margin": round(last["margin"], 5), "q": round(last["q"], 3), "epsilon": round(eps, 4),
                           "steps_per_s": round(sps, 1),
                           "mean_return_50": round(float(np.mean([x["return"] for x in rr])), 2) if rr else None,
                           "mean_laps_50": round(float(np.mean([x["laps"] for x in rr])), 3) if rr else None,
                           "wall_s": round(now - t_start, 1)}
                    m_w.writerow(row)
                    m_f.flush()
                    ep_f.flush()
                    if bar is not None:
                        bar.set_postfix(ret=row["mean_return_50"], laps=row["mean_laps_50"], eps=round(eps, 3), sps=round(sps))
        except KeyboardInterrupt:
            interrupted = True
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not tear the checkpoint
            try:
                if bar is not None:
                    bar.close()
                path = self.save()
                ep_f.close()
                m_f.close()
            finally:
                signal.signal(signal.SIGINT, old)
        rr = self.recent
        res = {"checkpoint": str(path), "steps": self.step, "episodes": self.episodes, "interrupted": interrupted,
               "wall_s": round(time.perf_counter() - t_start, 1), "demo_s": round(demo_s, 1),
               "total_wall_s": round(time.perf_counter() - t_all, 1),
               "mean_return_50": round(float(np.mean([x["return"] for x in rr])), 2) if rr else None,
               "mean_laps_50": round(float(np.mean([x["laps"] for x in rr])), 3) if rr else None}
        if self.init is not None:
            res["init_from"] = self.init
        (self.out / "result.json").write_text(json.dumps(res) + "\n")
        return res


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint file, or an error naming why it cannot be read."""
    p = Path(path)
    if not p.is_file():
        raise ConeracerError(f"checkpoint {p}: no such file (a run directory holds checkpoint.pt)")
    try:
        return torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises many types for a damaged file
        raise ConeracerError(f"checkpoint {p}: cannot be read ({str(e).splitlines()[0][:200]})") from None
