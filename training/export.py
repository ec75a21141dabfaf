"""`coneracer export`: a training checkpoint to the ONNX model the car runs.

The graph has one float input `obs` [batch, *encoder shape] and one output `q` [batch, actions].
Metadata (what the car checks before it drives, edge/policy/runner.py): `encoder` (id/version),
`action_table` (JSON), `profile`; and for the record `config_digest`, `config_name`,
`decision_period_s`, `trained_steps`, `commit` (git HEAD of the tree that exported it), and
`init_from` (JSON) for a run started from another run's network; `ensemble` (JSON: each member's
run, step and config digest) for a model that is the mean of several networks' Q-values; `speed_envelope` (JSON, edge/planning/envelope.py)
for a run trained under the car's speed envelope, which the car then applies too; `selection` (JSON)
for a snapshot chosen by `coneracer select` (the validation tracks, how many snapshots, its figures).

Parity: the exported model and the torch network are run on 1000 observations the training
environment produces (its own encoder on generated tracks, under random actions); the largest
absolute difference of any Q-value is printed and must be <= 1e-5, or the export fails and the
file is removed. The model is then loaded by the car's own runner (`OnnxPolicy`) as a last check.
"""

from __future__ import annotations

import json
import subprocess
import warnings
from pathlib import Path

import numpy as np

from edge.errors import ConeracerError
from edge.policy.runner import INPUT_NAME, OUTPUT_NAME

PARITY_TOL = 1e-5


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def parity_observations(env_cfg: dict, n: int = 1000, seed: int = 12345) -> np.ndarray:
    """Observations from the env to compare torch and onnxruntime on."""
    from training.env import ConeRacerEnv

    env = ConeRacerEnv(env_cfg)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    while len(out) < n:
        out.append(obs)
        a = env.expert_action() if rng.random() < 0.7 else int(rng.integers(env.action_space.n))
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            obs, _ = env.reset()
    return np.stack(out).astype(np.float32)


# what every member of an ensemble must share: the car reads them once for the whole model
SHARED = ("encoder", "profile", "action_table", "decision_period_s", "speed_envelope")


def load_networks(checkpoints):
    """(network, metadata, step, training config) for one checkpoint, or for several: their mean-Q
    ensemble (`training.dqn.QEnsemble`), each member checked to share `SHARED` with the first (the
    same encoder and action table fix the network's input and output shapes)."""
    from training.dqn import QEnsemble, QNet
    from training.train import load_checkpoint

    paths = [checkpoints] if isinstance(checkpoints, (str, Path)) else list(checkpoints)
    if not paths:
        raise ConeracerError("export: no checkpoint given")
    nets, cks = [], []
    for p in paths:
        ck = load_checkpoint(p)
        if cks:
            for k in SHARED:
                if ck["meta"].get(k) != cks[0]["meta"].get(k):
                    raise ConeracerError(f"ensemble: {p} has {k} {str(ck['meta'].get(k))[:60]!r}, {paths[0]} has "
                                         f"{str(cks[0]['meta'].get(k))[:60]!r}: members must share {', '.join(SHARED)}")
        net = QNet.from_spec(ck["learner"]["spec"])
        net.load_state_dict(ck["learner"]["q"])
        net.eval()
        nets.append(net)
        cks.append(ck)
    meta = dict(cks[0]["meta"])
    if len(nets) == 1:
        return nets[0], meta, int(cks[0]["step"]), cks[0]["config"]
    def run_of(p) -> str:  # runs/NAME/checkpoint.pt or runs/NAME/snapshots/step-N.pt
        d = Path(p).resolve().parent
        return d.parent.name if d.name == "snapshots" else d.name

    members = [{"file": Path(p).name, "run": run_of(p), "step": int(ck["step"]),
                "config_digest": ck["meta"].get("config_digest")} for p, ck in zip(paths, cks)]
    meta["ensemble"] = members
    return QEnsemble(nets).eval(), meta, max(m["step"] for m in members), cks[0]["config"]


def export(checkpoint, out: str | Path, *, parity_n: int = 1000, extra: dict | None = None) -> dict:
    """`checkpoint`: one checkpoint or snapshot, or a list of them (exported as their mean-Q
    ensemble: metadata `ensemble` names the members). `extra`: more metadata entries (strings),
    e.g. `selection` from `coneracer select`."""
    import onnx
    import onnxruntime as ort
    import torch

    from edge.policy.runner import OnnxPolicy
    from edge.profile import load_profile

    net, meta, step, config = load_networks(checkpoint)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(1, *net.obs_shape)
    tmp = out.with_suffix(".tmp.onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(net, (dummy,), str(tmp), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                          dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}}, opset_version=17,
                          dynamo=False)
    model = onnx.load(str(tmp))
    props = {"encoder": meta["encoder"], "action_table": meta["action_table"], "profile": meta["profile"],
             "config_digest": meta["config_digest"], "config_name": meta.get("config_name", ""),
             "decision_period_s": str(meta["decision_period_s"]), "trained_steps": str(step),
             **({"init_from": json.dumps(meta["init_from"])} if meta.get("init_from") else {}),
             **({"speed_envelope": meta["speed_envelope"]} if meta.get("speed_envelope") else {}),
             **({"ensemble": json.dumps(meta["ensemble"])} if meta.get("ensemble") else {}),
             "commit": _commit(), "producer": "coneracer export", **(extra or {})}
    del model.metadata_props[:]
    for k, v in props.items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    kind = f"mean of {len(meta['ensemble'])} Q-networks" if meta.get("ensemble") else "Q-network"
    model.doc_string = f"coneracer {kind} ({meta['encoder']}, {meta['profile']}, {step} steps)"
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    obs = parity_observations(config["env"], parity_n)
    sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
    got = sess.run([OUTPUT_NAME], {INPUT_NAME: obs})[0]
    with torch.no_grad():
        want = net(torch.as_tensor(obs)).numpy()
    diff = float(np.max(np.abs(got - want)))
    agree = float(np.mean(got.argmax(1) == want.argmax(1)))
    if not diff <= PARITY_TOL:
        tmp.unlink(missing_ok=True)
        raise ConeracerError(f"export parity failed: max |onnxruntime - torch| = {diff:.3g} > {PARITY_TOL} "
                             f"over {len(obs)} observations; nothing written")
    tmp.replace(out)
    OnnxPolicy(out, load_profile(meta["profile"]))  # the car's own checks
    return {"model": str(out), "bytes": out.stat().st_size, "parity_observations": len(obs),
            "max_abs_diff": diff, "argmax_agreement": agree, "metadata": props}


def set_planner(model_path, planner: str, out) -> dict:
    """A copy of an exported model whose metadata `planner` names the planner it drives under (its
    speed envelope's and boundary/4 hint's): the network and every other entry as they were, the
    planner it was trained under still in `speed_envelope`. Naming that one removes the key."""
    import onnx

    from edge.planning.envelope import EnvelopeSpec, planner_overrides
    from edge.policy.runner import OnnxPolicy
    from edge.profile import load_profile

    model_path, out = Path(model_path), Path(out)
    planner_overrides(planner)  # an id this build has
    if not model_path.is_file():
        raise ConeracerError(f"model {model_path}: no such file")
    model = onnx.load(str(model_path))
    props = {p.key: p.value for p in model.metadata_props}
    if not props.get("speed_envelope"):
        raise ConeracerError(f"model {model_path} was trained without a speed envelope: it has no planner to change")
    trained = EnvelopeSpec.from_json(props["speed_envelope"]).id
    props.pop("planner", None)
    if planner != trained:
        props["planner"] = planner
    del model.metadata_props[:]
    for k, v in props.items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(model)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.onnx")
    onnx.save(model, str(tmp))
    try:
        OnnxPolicy(tmp, load_profile(props["profile"]))  # the car's own checks
    except Exception:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(out)
    return {"model": str(out), "trained_under": trained, "planner": planner, "bytes": out.stat().st_size}
