"""DQN in torch: the Q-network, the replay buffer and the learner.

What it does, each part a config switch (training/configs/*.toml):
- a replay buffer of n-step transitions (`n_step`), uniform or proportional prioritized
  (`prioritized`, with importance weights annealed to 1);
- a target network, synced every `target_sync_steps` or every `target_sync_episodes`;
- Double DQN targets (`double`), a dueling head (`dueling`), Huber or squared loss (`loss`),
  gradient-norm clipping (`grad_clip`), Adam or SGD (`optimizer`);
- epsilon: linear from `eps_start` to `eps_end` over `eps_decay_steps`, or multiplied by
  `eps_decay_per_episode` after each episode (the seed report's 0.995);
- demonstrations (`demo_steps` > 0, DQfD, Hester et al. 2018): transitions of the car's own pure
  pursuit are kept in the buffer for good, the learner pre-trains on them (`pretrain_updates`) and
  adds a large-margin loss on them (`demo_margin`, `demo_weight`) to the TD loss. Off by default
  in `seed-report`; it is what makes training take minutes instead of hours;
- expert labels on the agent's own transitions (`expert_weight` > 0, in the manner of DAgger, Ross
  et al. 2011, inside DQfD's loss): every state the learner visits is stored with the action the
  car's pure pursuit would take there, and the same large-margin loss pulls the greedy action
  towards it, weighted `expert_weight`. Demonstrations alone show only the states an expert
  visits; a learner that drifts off that line (late into a corner, a wall of cones ahead) meets
  states no demonstration covers, and those are where the labels teach the recovery. The TD loss
  still ranks the actions by return, so where the expert's rounded action does worse the
  network may learn otherwise.

Seeded and deterministic on CPU (torch deterministic algorithms, one generator for everything).
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge.errors import ConeracerError


@dataclass
class DqnConfig:
    """A training run's settings: the DQN's and the env's (`[env]`), from a TOML config."""
    name: str = "default"
    seed: int = 0
    total_steps: int = 300_000
    n_envs: int = 1
    hidden: list = field(default_factory=lambda: [256, 256])
    dueling: bool = True
    double: bool = True
    n_step: int = 3
    gamma: float = 0.98
    optimizer: str = "adam"  # adam | sgd
    lr: float = 5e-4
    batch_size: int = 128
    buffer_size: int = 200_000
    learning_starts: int = 2_000
    train_freq: int = 2  # env steps per gradient update
    target_sync_steps: int = 2_000  # 0: sync by episodes instead
    target_sync_episodes: int = 0
    loss: str = "huber"  # huber | mse
    grad_clip: float = 10.0
    eps_start: float = 1.0
    eps_end: float = 0.02
    eps_decay_steps: int = 50_000
    eps_decay_per_episode: float = 0.0  # > 0: multiply per episode instead of the linear schedule
    prioritized: bool = False
    per_alpha: float = 0.6
    per_beta0: float = 0.4
    demo_steps: int = 0
    demo_fraction: float = 0.25  # share of each batch drawn from the demonstrations
    pretrain_updates: int = 0
    demo_margin: float = 0.8
    demo_weight: float = 1.0
    expert_weight: float = 0.0  # large-margin loss towards the expert's action on the agent's own transitions
    checkpoint_every_steps: int = 25_000
    torch_threads: int = 1
    env: dict = field(default_factory=dict)  # training.env.EnvConfig fields

    @classmethod
    def load(cls, path: str | Path) -> "DqnConfig":
        from edge.runtime.config import read_toml

        return cls.from_dict(read_toml(path, "training config"), str(path))

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> "DqnConfig":
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ConeracerError(f"{where}: unknown keys {bad}; known: {sorted(known)}")
        cfg = cls(**d)
        if cfg.optimizer not in ("adam", "sgd"):
            raise ConeracerError(f"{where}: optimizer {cfg.optimizer!r}: use adam or sgd")
        if cfg.loss not in ("huber", "mse"):
            raise ConeracerError(f"{where}: loss {cfg.loss!r}: use huber or mse")
        if cfg.target_sync_steps <= 0 and cfg.target_sync_episodes <= 0:
            raise ConeracerError(f"{where}: set target_sync_steps or target_sync_episodes")
        return cfg

    def as_dict(self) -> dict:
        return asdict(self)

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:16]


# -- the network -------------------------------------------------------------------------------
class QNet(nn.Module):
    """An MLP over a flat observation (boundary) or a small CNN over a raster (bitmap), with a
    dueling head (value + advantage - mean advantage) or a plain one."""

    def __init__(self, obs_shape: tuple[int, ...], n_actions: int, hidden=(256, 256), dueling: bool = True):
        super().__init__()
        self.obs_shape, self.n_actions, self.hidden, self.dueling = tuple(obs_shape), n_actions, list(hidden), dueling
        if len(obs_shape) == 3:
            c, h, w = obs_shape
            self.body = nn.Sequential(
                nn.Conv2d(c, 16, 5, stride=2, padding=2), nn.ReLU(),
                nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(), nn.Flatten())
            with torch.no_grad():
                n = self.body(torch.zeros(1, *obs_shape)).shape[1]
        else:
            self.body, n = nn.Flatten(), int(np.prod(obs_shape))
        layers = []
        for h in hidden:
            layers += [nn.Linear(n, h), nn.ReLU()]
            n = h
        self.trunk = nn.Sequential(*layers)
        if dueling:
            self.value, self.adv = nn.Linear(n, 1), nn.Linear(n, n_actions)
        else:
            self.head = nn.Linear(n, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        z = self.trunk(self.body(obs))
        if self.dueling:
            a = self.adv(z)
            return self.value(z) + a - a.mean(dim=1, keepdim=True)
        return self.head(z)

    def spec(self) -> dict:
        return {"obs_shape": list(self.obs_shape), "n_actions": self.n_actions, "hidden": self.hidden, "dueling": self.dueling}

    @classmethod
    def from_spec(cls, spec: dict) -> "QNet":
        return cls(tuple(spec["obs_shape"]), spec["n_actions"], spec["hidden"], spec["dueling"])


class QEnsemble(nn.Module):
    """The mean Q-value of several networks over the same observation: one model for the car
    (`coneracer export A B C`, `coneracer select --ensemble K`). Snapshots of one run fail on
    different tracks; the shipped model, the mean of one run's 5 best snapshots on validation
    tracks, lapped 77 of 85 eval tracks where single snapshots of the run lapped 70 to 72
    (docs/results/training.md)."""

    def __init__(self, nets):
        super().__init__()
        self.nets = nn.ModuleList(nets)
        self.obs_shape, self.n_actions = nets[0].obs_shape, nets[0].n_actions

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.stack([n(obs) for n in self.nets]).mean(dim=0)


# -- the replay buffer ---------------------------------------------------------------------------
class Replay:
    """A ring of n-step transitions (obs, action, discounted return, bootstrap obs, discount),
    with an optional protected prefix of demonstrations that is never overwritten."""

    def __init__(self, capacity: int, obs_shape, rng: np.random.Generator, prioritized: bool = False,
                 alpha: float = 0.6):
        self.cap = int(capacity)
        self.obs = np.zeros((self.cap, *obs_shape), np.float32)
        self.next_obs = np.zeros((self.cap, *obs_shape), np.float32)
        self.action = np.zeros(self.cap, np.int64)
        self.ret = np.zeros(self.cap, np.float32)
        self.disc = np.zeros(self.cap, np.float32)  # gamma^k, 0 when the episode ended inside the window
        self.demo = np.zeros(self.cap, bool)
        self.label = np.full(self.cap, -1, np.int64)  # the expert's action in obs (-1: none)
        self.prio = np.zeros(self.cap, np.float64)
        self.rng, self.prioritized, self.alpha = rng, prioritized, alpha
        self.max_prio = 1.0
        self.n_demo = 0  # [0, n_demo) holds demonstrations
        self.pos = 0
        self.size = 0

    def add(self, obs, action, ret, next_obs, disc, label: int = -1, demo: bool = False) -> None:
        if demo:
            if self.n_demo >= self.cap // 2:
                return
            i = self.n_demo
            self.n_demo += 1
            self.pos = max(self.pos, self.n_demo)
        else:
            if self.pos >= self.cap:
                self.pos = self.n_demo
            i = self.pos
            self.pos += 1
        self.obs[i], self.action[i], self.ret[i], self.next_obs[i], self.disc[i], self.demo[i] = obs, action, ret, next_obs, disc, demo
        self.label[i] = label
        self.prio[i] = self.max_prio  # new transitions are replayed at least once soon
        self.size = max(self.size, i + 1)

    def sample(self, batch: int, demo_fraction: float = 0.0, beta: float = 0.4):
        if not self.n_demo:
            n_demo = 0
        elif self.size == self.n_demo:  # only demonstrations so far (pre-training)
            n_demo = batch
        else:
            n_demo = int(round(batch * demo_fraction))
        parts, weights = [], []
        for lo, hi, k in ((0, self.n_demo, n_demo), (self.n_demo, self.size, batch - n_demo)):
            if k <= 0 or hi <= lo:
                continue
            if self.prioritized:
                p = self.prio[lo:hi] ** self.alpha
                p /= p.sum()
                idx = self.rng.choice(hi - lo, k, p=p)
                w = ((hi - lo) * p[idx]) ** (-beta)
                weights.append(w / w.max())
                parts.append(idx + lo)
            else:
                parts.append(self.rng.integers(lo, hi, k))
                weights.append(np.ones(k))
        idx = np.concatenate(parts)
        return idx, np.concatenate(weights).astype(np.float32)

    def update_priorities(self, idx, td_abs) -> None:
        self.prio[idx] = np.abs(td_abs) + 1e-3 + np.where(self.demo[idx], 0.1, 0.0)
        self.max_prio = max(self.max_prio, float(self.prio[idx].max()))

    def state(self) -> dict:
        n = self.size
        return {"obs": self.obs[:n], "next_obs": self.next_obs[:n], "action": self.action[:n], "ret": self.ret[:n],
                "disc": self.disc[:n], "demo": self.demo[:n], "prio": self.prio[:n], "label": self.label[:n],
                "meta": np.array([self.n_demo, self.pos, self.size])}

    def load_state(self, d) -> None:
        n = int(d["meta"][2])
        for k in ("obs", "next_obs", "action", "ret", "disc", "demo", "prio"):
            getattr(self, k)[:n] = d[k]
        self.label[:n] = d["label"] if "label" in d else -1  # a buffer saved before labels existed
        self.n_demo, self.pos, self.size = (int(v) for v in d["meta"])
        self.max_prio = float(self.prio[:self.size].max()) if self.size else 1.0


class NStep:
    """Turns one env's 1-step transitions into n-step ones."""

    def __init__(self, n: int, gamma: float):
        self.n, self.gamma = n, gamma
        self.q: list = []

    def push(self, obs, action, reward, next_obs, terminated: bool, ended: bool, label: int = -1):
        """Returns the n-step transitions (obs, action, return, bootstrap obs, discount, label) that
        are complete now (all pending ones when `ended`); `label` travels with `obs`."""
        self.q.append((obs, action, reward, label))
        out = []
        while self.q and (len(self.q) >= self.n or ended):
            ret = sum(r * self.gamma**k for k, (_, _, r, _) in enumerate(self.q))
            disc = 0.0 if terminated else self.gamma ** len(self.q)
            o, a, _, lab = self.q[0]
            out.append((o, a, ret, next_obs, disc, lab))
            self.q.pop(0)
            if not ended:
                break
        if ended:
            self.q.clear()
        return out


# -- the learner -----------------------------------------------------------------------------------
class Learner:
    """The DQN learner: online and target Q-networks, the optimiser and the update."""

    def __init__(self, cfg: DqnConfig, obs_shape, n_actions: int, device: str = "cpu"):
        self.cfg, self.device = cfg, torch.device(device)
        torch.manual_seed(cfg.seed)
        self.q = QNet(obs_shape, n_actions, cfg.hidden, cfg.dueling).to(self.device)
        self.target = copy.deepcopy(self.q)
        self.target.requires_grad_(False)
        if cfg.optimizer == "adam":
            self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        else:
            self.opt = torch.optim.SGD(self.q.parameters(), lr=cfg.lr)
        self.updates = 0
        self.n_actions = n_actions

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        q = self.q(torch.as_tensor(obs, device=self.device))
        return q.argmax(dim=1).cpu().numpy()

    def sync(self) -> None:
        self.target.load_state_dict(self.q.state_dict())

    def update(self, buf: Replay, batch: int, demo_fraction: float, beta: float, demo_only: bool = False) -> dict:
        c = self.cfg
        idx, w = buf.sample(batch, 1.0 if demo_only else demo_fraction, beta)
        dev = self.device
        obs = torch.as_tensor(buf.obs[idx], device=dev)
        nxt = torch.as_tensor(buf.next_obs[idx], device=dev)
        act = torch.as_tensor(buf.action[idx], device=dev)
        ret = torch.as_tensor(buf.ret[idx], device=dev)
        disc = torch.as_tensor(buf.disc[idx], device=dev)
        demo = torch.as_tensor(buf.demo[idx], device=dev)
        label = torch.as_tensor(buf.label[idx], device=dev)
        weights = torch.as_tensor(w, device=dev)
        q_all = self.q(obs)
        q = q_all.gather(1, act[:, None]).squeeze(1)
        with torch.no_grad():
            if c.double:
                a_next = self.q(nxt).argmax(dim=1, keepdim=True)
                q_next = self.target(nxt).gather(1, a_next).squeeze(1)
            else:
                q_next = self.target(nxt).max(dim=1).values
            y = ret + disc * q_next
        td = q - y
        per = nn.functional.smooth_l1_loss(q, y, reduction="none") if c.loss == "huber" else 0.5 * td * td
        loss = (weights * per).mean()
        margin_loss = torch.zeros((), device=dev)
        if demo.any() and c.demo_weight > 0:
            qd = q_all[demo]
            m = torch.full_like(qd, c.demo_margin)
            m.scatter_(1, act[demo][:, None], 0.0)
            margin_loss = ((qd + m).max(dim=1).values - q[demo]).mean()
            loss = loss + c.demo_weight * margin_loss
        lab = (label >= 0) & ~demo
        if c.expert_weight > 0 and lab.any():
            ql = q_all[lab]
            m = torch.full_like(ql, c.demo_margin)
            m.scatter_(1, label[lab][:, None], 0.0)
            expert_loss = ((ql + m).max(dim=1).values - ql.gather(1, label[lab][:, None]).squeeze(1)).mean()
            loss = loss + c.expert_weight * expert_loss
            margin_loss = margin_loss + expert_loss.detach()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if c.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.q.parameters(), c.grad_clip)
        self.opt.step()
        self.updates += 1
        if buf.prioritized:
            buf.update_priorities(idx, td.detach().abs().cpu().numpy())
        return {"loss": float(loss.detach()), "margin": float(margin_loss.detach()), "q": float(q.detach().mean())}

    def state(self) -> dict:
        return {"q": self.q.state_dict(), "target": self.target.state_dict(), "opt": self.opt.state_dict(),
                "updates": self.updates, "spec": self.q.spec()}

    def load_state(self, d: dict) -> None:
        self.q.load_state_dict(d["q"])
        self.target.load_state_dict(d["target"])
        self.opt.load_state_dict(d["opt"])
        self.updates = int(d["updates"])
