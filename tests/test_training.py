"""The training side: the gymnasium env, the DQN learner, export parity, eval, and the CLI."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training tests need the train extra (torch)")
gym = pytest.importorskip("gymnasium")

from edge.policy.runner import OnnxPolicy, PolicyError  # noqa: E402
from training.dqn import DqnConfig, NStep, Replay  # noqa: E402
from training.env import ENV_ID, ConeRacerEnv, circle_track, make_vec, register  # noqa: E402
from training.train import Trainer  # noqa: E402

SMALL = {"hidden": [32, 32], "total_steps": 300, "learning_starts": 100, "batch_size": 32, "buffer_size": 2000,
         "checkpoint_every_steps": 10_000, "env": {"tracks": "circle", "max_episode_s": 10.0}}


@pytest.mark.parametrize("encoder", ["boundary/4", "bitmap"])
def test_env_passes_gymnasiums_checker(encoder):
    from gymnasium.utils.env_checker import check_env

    env = ConeRacerEnv({"encoder": encoder, "tracks": "hard", "track_pool": 5})
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == env.encoder.shape and env.observation_space.contains(obs)
    assert env.action_space.n == len(env.table) == 105


def test_the_env_trains_under_the_planner_its_config_names():
    """env.speed_envelope_id picks the planner of the envelope, of boundary/4's hint and of the
    demonstrations (the shipped config pins the shipped model's, map-pursuit/2); default: the newest."""
    from edge.errors import ConeracerError
    from edge.planning.envelope import ENVELOPE_ID, ENVELOPES
    from training.cli import config_path

    env = ConeRacerEnv({"encoder": "boundary/4", "tracks": "hard", "track_pool": 2, "speed_envelope": 0.35,
                        "speed_envelope_id": "map-pursuit/2"})
    assert env.envelope.spec.id == "map-pursuit/2" and env.hinter.spec.id == "map-pursuit/2"
    assert not env.expert.pursuit.p.boundary_edges and not env.envelope.planner.p.boundary_edges
    new = ConeRacerEnv({"encoder": "boundary/4", "tracks": "hard", "track_pool": 2})
    assert new.envelope is None and new.hinter.spec.id == ENVELOPE_ID
    assert new.expert.pursuit.p.boundary_edges == ENVELOPES[ENVELOPE_ID]["boundary_edges"] is True
    with pytest.raises(ConeracerError, match="map-pursuit/9"):
        ConeRacerEnv({"tracks": "hard", "track_pool": 2, "speed_envelope_id": "map-pursuit/9"})
    assert DqnConfig.load(config_path("default")).env["speed_envelope_id"] == "map-pursuit/2"


def test_registered_id_and_vector_env_step_many_tracks():
    register()
    env = gym.make(ENV_ID, tracks="hard", track_pool=5)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (37,)
    vec = make_vec(3, {"tracks": "hard", "track_pool": 50})
    obs, infos = vec.reset(seed=[1, 2, 3])
    assert obs.shape == (3, 37)
    names = set(infos["track"])
    assert len(names) >= 2, f"each sub-env draws its own track, got {names}"
    obs, r, term, trunc, _ = vec.step(np.array([22, 22, 22]))
    assert obs.shape == (3, 37) and r.shape == (3,)


def test_a_joined_track_spec_draws_from_each_generator():
    env = ConeRacerEnv({"tracks": "hard+tight", "track_pool": 1000})
    kinds = {env.reset(seed=s)[1]["track"].split("-")[0] for s in range(12)}
    assert kinds == {"hard", "tight"}


def test_slam_like_map_errors():
    """Missed cones, flipped colours and false landmarks change what the map holds; the drifting
    pose error keeps a cone consistent with the pose of its first sighting and off once the drift
    has moved on."""
    from edge.planning.polyline import to_car_frame

    base = {"tracks": "hard", "track_pool": 5, "map_noise_m": 0.0}
    clean = ConeRacerEnv(base)
    clean.reset(seed=4)
    n = len(clean.world.cones)
    env = ConeRacerEnv({**base, "miss_prob": 0.5})
    env.reset(seed=4)
    assert 0.3 * n < len(env.cones) < 0.7 * n
    env = ConeRacerEnv({**base, "colour_flip": 1.0})
    env.reset(seed=4)
    by = np.isin(clean.world.cone_colour, (0, 1))
    assert np.all(env.colour[by] != clean.world.cone_colour[by]) and np.isin(env.colour[by], (0, 1)).all()
    env = ConeRacerEnv({**base, "false_per_100m": 10.0})
    env.reset(seed=4)
    assert len(env.cones) > n + 5
    assert np.array_equal(env.cones[:n], clean.world.cones)

    env = ConeRacerEnv({**base, "drift_m": 1.0, "drift_rad": 0.05, "drift_tau_s": 2.0, "pose_noise_m": 0.0,
                        "pose_noise_rad": 0.0, "recent_s": 1000.0})
    env.reset(seed=4)
    assert np.abs(env.drift).max() > 0
    first = np.flatnonzero(env.seen > 0)
    assert len(first)
    v = env._view()
    true_local = to_car_frame(env.world.state.pose()[0], env.cones[first])
    seen_local = to_car_frame(v.pose, env.mapped[first])
    # locally consistent (to the small-angle rotation the env applies: 0.5 drift_rad^2 x range)
    np.testing.assert_allclose(seen_local, true_local, atol=0.5 * np.abs(env.drift[2]) ** 2 * 5.0 + 1e-9)
    for _ in range(200):  # 10 s: the drift has moved on
        env.step(52)
    later = to_car_frame(env._view().pose, env.mapped[first]) - to_car_frame(env.world.state.pose()[0], env.cones[first])
    assert np.abs(later).max() > 0.05  # rc metres; the drift's std is 0.3 m here


def test_reset_draws_a_new_training_track_and_seeds_replay():
    env = ConeRacerEnv({"tracks": "hard", "track_pool": 1000})
    names = {env.reset(seed=s)[1]["track"] for s in range(6)}
    assert len(names) >= 5
    assert all(int(n.split("-")[1].split("@")[0]) >= 100_000 for n in names), "training seeds only"
    a = ConeRacerEnv({"tracks": "hard"})
    b = ConeRacerEnv({"tracks": "hard"})
    oa, ob = a.reset(seed=7)[0], b.reset(seed=7)[0]
    for _ in range(20):
        ra, rb = a.step(24), b.step(24)
        assert np.array_equal(ra[0], rb[0]) and ra[1] == rb[1]
    assert np.array_equal(oa, ob)


def test_the_speed_envelope_caps_what_full_throttle_does_in_the_env():
    """With the envelope the env carries out an action as the car's runner will: full throttle
    held from a standing start reaches the planner's speed and no more; without it, the cap."""
    from edge.errors import ConeracerError

    def top_speed(envelope):
        env = ConeRacerEnv({"tracks": "hard", "track_pool": 3, "speed_envelope": envelope, "random_start": False})
        env.reset(seed=0)
        full = int(np.flatnonzero((env.table.steer_rad == 0.0) & (env.table.accel_mps2 == env.table.accel_mps2.max()))[0])
        v = []
        for _ in range(40):  # 2 s
            _, _, term, trunc, _ = env.step(full)
            v.append(float(env.world.state.vx[0]))
            if term or trunc:
                break
        return max(v), env

    free, _ = top_speed(0.0)
    capped, env = top_speed(0.35)
    v_ref = env.envelope.limit(env._last_view)
    assert capped < 0.8 * free, (capped, free)
    assert capped <= v_ref + 0.5, (capped, v_ref)
    with pytest.raises(ConeracerError, match="speed_envelope"):
        ConeRacerEnv({"speed_envelope": 2.0})


def test_boundary_4_in_the_env_carries_the_expert_planners_suggestion():
    """In training the hint is the car's: the same map pursuit on the same (noisy) view that the
    demonstrations come from, so the last two inputs are the expert's steering and speed; with the
    envelope at the hint's budget the env's cap uses that same plan (one planner call a step)."""
    for envelope in (0.35, 0.0):
        env = ConeRacerEnv({"tracks": "hard", "track_pool": 3, "encoder": "boundary/4", "speed_envelope": envelope})
        obs, _ = env.reset(seed=2)
        assert (env.hinter is env.envelope) == (envelope == 0.35)
        for _ in range(30):
            d = env.expert.decide(env._last_view)
            assert obs[-2] == pytest.approx(d.steer_rad / env.profile.steering.max_rad, abs=1e-6)
            assert obs[-1] == pytest.approx(min(d.info["v_ref"] / env.profile.max_speed_mps, 1.0), abs=1e-3)
            obs, _, term, trunc, _ = env.step(env.nearest_action(d.steer_rad, d.accel_mps2))
            if term or trunc:
                break


def test_progress_reward_pays_for_driving_and_punishes_leaving_the_track():
    env = ConeRacerEnv({"tracks": "circle", "random_start": False, "reward_scale": 1.0})
    env.reset(seed=0)
    gain = sum(env.step(env.expert_action())[1] for _ in range(40))
    assert gain > 5.0, f"driving along the circle must pay, got {gain}"
    env.reset(seed=0)
    # full throttle, full right lock off a left-hand circle: out of the track, a penalty, the end
    hard_right = env.nearest_action(-env.profile.steering.max_rad, 10.0)
    for _ in range(400):
        _, r, term, trunc, info = env.step(hard_right)
        if term or trunc:
            break
    assert term and info["off_track"] and r < -10.0


def test_checkpoint_reward_is_the_seeds():
    env = ConeRacerEnv({"tracks": "circle", "reward": "checkpoint", "random_start": False, "reward_scale": 1.0})
    env.reset(seed=0)
    n = env.n_checkpoints
    total, claimed = 0.0, 0
    last = 0.0
    for _ in range(200):
        _, r, term, trunc, info = env.step(env.expert_action())
        if info["checkpoints"]:
            dt = max(env.t - last, env.period)  # time since the last claim
            assert r == pytest.approx(sum((n - (claimed + j)) / dt for j in range(info["checkpoints"])))
            claimed += info["checkpoints"]
            last = env.t
        total += r
        if term or trunc:
            break
    assert claimed >= 3 and total > 0


def test_nstep_returns_and_the_protected_demonstrations():
    ns = NStep(3, 0.5)
    assert ns.push("o0", 0, 1.0, "o1", False, False) == []
    assert ns.push("o1", 1, 2.0, "o2", False, False) == []
    (o, a, ret, nxt, disc, label), = ns.push("o2", 2, 4.0, "o3", False, False)
    assert label == -1
    assert (o, a, nxt) == ("o0", 0, "o3") and ret == pytest.approx(1 + 0.5 * 2 + 0.25 * 4) and disc == 0.125
    tail = ns.push("o3", 3, 8.0, "o4", True, True)  # terminal: the rest flush with no bootstrap
    assert [t[0] for t in tail] == ["o1", "o2", "o3"] and all(t[4] == 0.0 for t in tail)
    assert tail[-1][2] == 8.0
    buf = Replay(10, (2,), np.random.default_rng(0))
    for i in range(3):
        buf.add(np.full(2, i), 0, 0.0, np.zeros(2), 1.0, demo=True)
    for i in range(30):
        buf.add(np.full(2, 100 + i), 1, 0.0, np.zeros(2), 1.0)
    assert buf.n_demo == 3 and buf.size == 10
    assert list(buf.obs[:3, 0]) == [0, 1, 2], "demonstrations are never overwritten"
    idx, w = buf.sample(8, 0.5)
    assert (idx < 3).sum() == 4 and np.all(w == 1.0)


def test_expert_labels_travel_with_their_state_and_pull_the_greedy_action():
    """expert_weight: a transition the agent took is stored with the expert's action in its first
    state, and the large-margin loss makes that action the greedy one where the returns do not
    tell the actions apart; with expert_weight 0 the labels are ignored."""
    from training.dqn import Learner

    ns = NStep(2, 0.9)
    ns.push("s0", 3, 1.0, "s1", False, False, label=11)
    (o, a, _, _, _, label), = ns.push("s1", 4, 1.0, "s2", False, False, label=12)
    assert (o, a, label) == ("s0", 3, 11)
    rng = np.random.default_rng(0)
    greedy = {}
    for w in (0.0, 1.0):
        cfg = DqnConfig.from_dict({"hidden": [16], "lr": 0.01, "expert_weight": w, "seed": 1})
        buf = Replay(256, (4,), np.random.default_rng(0))
        for _ in range(256):
            buf.add(rng.normal(size=4).astype(np.float32), int(rng.integers(6)), 0.0, np.zeros(4, np.float32), 0.0, label=5)
        learner = Learner(cfg, (4,), 6)
        for _ in range(200):
            learner.update(buf, 64, 0.0, 0.4)
        greedy[w] = learner.act(buf.obs[:64])
    assert np.all(greedy[1.0] == 5)
    assert not np.all(greedy[0.0] == 5)


def test_seed_report_config_reproduces_the_seeds_setup():
    from training.cli import config_path

    c = DqnConfig.load(config_path("seed-report"))
    assert c.hidden == [600] * 4 and c.optimizer == "sgd" and c.lr == 0.001 and c.buffer_size == 20000
    assert c.eps_decay_per_episode == 0.995 and c.target_sync_episodes == 10 and c.target_sync_steps == 0
    assert c.env["reward"] == "checkpoint" and c.env["reward_scale"] == 1.0 and not c.double and not c.dueling and c.demo_steps == 0


def test_bad_config_is_named():
    from edge.errors import ConeracerError

    with pytest.raises(ConeracerError, match="unknown keys.*learning_rate"):
        DqnConfig.from_dict({"learning_rate": 0.1})
    with pytest.raises(ConeracerError, match="env config: unknown keys.*trakcs"):
        ConeRacerEnv({"trakcs": "hard"})


def _greedy_laps(trainer, episodes=3):
    env = ConeRacerEnv(trainer.env_cfg)
    laps = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=1000 + ep)
        while True:
            a = int(trainer.learner.act(obs[None])[0])
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                laps.append(info["episode_result"]["laps_completed"])
                break
    return laps


def test_dqn_learns_a_lap_of_a_wide_circle(tmp_path):
    """The tiny task: no demonstrations, a seeded budget of 10,000 steps (under a minute)."""
    from training.cli import config_path

    cfg = DqnConfig.load(config_path("circle"))
    tr = Trainer(cfg, tmp_path / "run", progress=False)
    before = _greedy_laps(tr)
    res = tr.run()
    assert res["steps"] == cfg.total_steps and not res["interrupted"]
    after = _greedy_laps(tr)
    assert sum(before) == 0, f"an untrained network does not lap ({before})"
    # two of three seeded greedy episodes: the tiny budget's last few updates land differently on
    # different CPUs' float kernels (one machine laps 3 of 3, another 2 of 3), never 0
    assert sum(a >= 1 for a in after) >= 2, f"the trained greedy policy laps the circle, got {after}"
    rows = (tmp_path / "run" / "episodes.csv").read_text().splitlines()
    assert len(rows) > 10 and rows[0].startswith("episode,step,return")


def test_training_is_deterministic_and_resumes(tmp_path):
    cfg = DqnConfig.from_dict(SMALL)
    a = Trainer(cfg, tmp_path / "a", progress=False)
    a.run()
    b = Trainer(cfg, tmp_path / "b", progress=False)
    b.run()
    for k, v in a.learner.q.state_dict().items():
        assert torch.equal(v, b.learner.q.state_dict()[k]), f"{k} differs between two seeded runs"
    more = DqnConfig.from_dict({**SMALL, "total_steps": 500})
    c = Trainer(more, tmp_path / "a", progress=False)
    c.resume()
    assert c.step == 300 and c.learner.updates == a.learner.updates and c.buf.size == a.buf.size
    c.run()
    assert c.step == 500
    other = DqnConfig.from_dict({**SMALL, "lr": 0.01})
    from edge.errors import ConeracerError

    with pytest.raises(ConeracerError, match="another config"):
        Trainer(other, tmp_path / "a", progress=False).resume()
    # a checkpoint written before a config key existed resumes under that key's default
    ck = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    del ck["config"]["expert_weight"]
    torch.save(ck, tmp_path / "a" / "checkpoint.pt")
    Trainer(more, tmp_path / "a", progress=False).resume()
    with pytest.raises(ConeracerError, match="another config"):
        Trainer(DqnConfig.from_dict({**SMALL, "expert_weight": 0.5}), tmp_path / "a", progress=False).resume()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from training.export import export

    d = tmp_path_factory.mktemp("exp")
    cfg = {**SMALL, "env": {**SMALL["env"], "speed_envelope": 0.35}}  # trained under the car's speed envelope
    tr = Trainer(DqnConfig.from_dict(cfg), d / "run", progress=False)
    tr.run()
    res = export(d / "run" / "checkpoint.pt", d / "model.onnx")
    return d, res


def test_a_run_can_start_from_another_runs_network(exported, tmp_path, rc):
    """--init (fine-tuning): the network starts as the other run's, the rest fresh; the source is
    recorded and travels into the exported model; a network of another shape is refused."""
    from edge.errors import ConeracerError
    from training.export import export

    d, _ = exported
    src = torch.load(d / "run" / "checkpoint.pt", weights_only=False)["learner"]["q"]
    cfg = DqnConfig.from_dict({**SMALL, "total_steps": 200, "demo_steps": 0, "env": {**SMALL["env"], "tracks": "circle"}})
    tr = Trainer(cfg, tmp_path / "ft", progress=False)
    info = tr.init_from(d / "run")
    assert info["steps"] == 300 and len(info["sha256"]) == 64
    for k, v in tr.learner.q.state_dict().items():
        assert torch.equal(v, src[k]) and torch.equal(tr.learner.target.state_dict()[k], src[k])
    assert tr.step == 0 and tr.buf.size == 0
    tr.run()
    assert json.loads((tmp_path / "ft" / "init.json").read_text())["sha256"] == info["sha256"]
    assert json.loads((tmp_path / "ft" / "result.json").read_text())["init_from"]["steps"] == 300
    res = export(tmp_path / "ft" / "checkpoint.pt", tmp_path / "ft.onnx")
    assert json.loads(OnnxPolicy(tmp_path / "ft.onnx", rc).metadata["init_from"])["sha256"] == info["sha256"]
    wide = DqnConfig.from_dict({**SMALL, "hidden": [64, 64]})
    with pytest.raises(ConeracerError, match="network is"):
        Trainer(wide, tmp_path / "w", progress=False).init_from(d / "run" / "checkpoint.pt")
    with pytest.raises(ConeracerError, match="no such file"):
        Trainer(cfg, tmp_path / "x", progress=False).init_from(tmp_path / "nothing")
    assert res["max_abs_diff"] <= 1e-5


def test_export_parity_and_metadata(exported, rc):
    d, res = exported
    assert res["parity_observations"] == 1000 and res["max_abs_diff"] <= 1e-5
    meta = res["metadata"]
    assert meta["encoder"] == "boundary/4" and meta["profile"] == "rc-1-10" and len(meta["config_digest"]) == 16
    from edge.planning.envelope import ENVELOPE_ID

    assert json.loads(meta["speed_envelope"]) == {"id": ENVELOPE_ID, "aggressiveness": 0.35}
    pol = OnnxPolicy(d / "model.onnx", rc)
    assert pol.metadata["trained_steps"] == "300" and pol.metadata["action_table"] == pol.table.to_json()
    assert pol.envelope is not None and pol.envelope.spec.aggressiveness == 0.35  # the car applies it too
    assert OnnxPolicy(d / "model.onnx", rc, envelope=None).envelope is None



def test_an_exported_model_can_be_set_to_drive_under_another_planner(exported, tmp_path, rc):
    """`coneracer export MODEL.onnx --planner ID`: the same network and metadata plus `planner`; the
    car then drives it under that planner; naming the planner it was trained under gives the
    original file back; a model without an envelope, an unknown id and checkpoints are refused."""
    import onnx

    from edge.errors import ConeracerError
    from edge.planning.envelope import ENVELOPE_ID
    from training.export import set_planner

    d, _ = exported
    src = d / "model.onnx"
    assert ENVELOPE_ID == "map-pursuit/4"
    res = set_planner(src, "map-pursuit/2", tmp_path / "p1.onnx")
    assert res["trained_under"] == ENVELOPE_ID and res["planner"] == "map-pursuit/2"
    a, b = onnx.load(str(src)), onnx.load(str(tmp_path / "p1.onnx"))
    assert a.graph.SerializeToString() == b.graph.SerializeToString()
    meta_a, meta_b = ({p.key: p.value for p in m.metadata_props} for m in (a, b))
    assert meta_b == {**meta_a, "planner": "map-pursuit/2"}
    pol = OnnxPolicy(tmp_path / "p1.onnx", rc)
    assert pol.envelope.spec.id == "map-pursuit/2" and json.loads(pol.metadata["speed_envelope"])["id"] == ENVELOPE_ID
    set_planner(tmp_path / "p1.onnx", ENVELOPE_ID, tmp_path / "back.onnx")
    assert (tmp_path / "back.onnx").read_bytes() == src.read_bytes()
    with pytest.raises(ConeracerError, match="map-pursuit/9.*only"):
        set_planner(src, "map-pursuit/9", tmp_path / "x.onnx")
    bare = tmp_path / "bare.onnx"
    m = onnx.load(str(src))
    keep = [p for p in m.metadata_props if p.key != "speed_envelope"]
    del m.metadata_props[:]
    m.metadata_props.extend(keep)
    onnx.save(m, str(bare))
    with pytest.raises(ConeracerError, match="without a speed envelope"):
        set_planner(bare, "map-pursuit/4", tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()
    r = subprocess.run([sys.executable, "-m", "training", "export", str(d / "run" / "checkpoint.pt"), "--planner",
                        "map-pursuit/4", "--out", str(tmp_path / "y.onnx")], capture_output=True, text=True)
    assert r.returncode != 0 and "one exported model" in r.stderr, r.stderr

def test_an_ensemble_exports_the_mean_q_of_its_members_as_one_model(exported, tmp_path, rc):
    import onnxruntime as ort

    from edge.errors import ConeracerError
    from training.dqn import QNet
    from training.export import export

    d, _ = exported
    other = Trainer(DqnConfig.from_dict({**SMALL, "seed": 3, "env": {**SMALL["env"], "speed_envelope": 0.35}}), tmp_path / "b",
                    progress=False)
    other.run()
    res = export([d / "run" / "checkpoint.pt", tmp_path / "b" / "checkpoint.pt"], tmp_path / "ens.onnx")
    assert res["max_abs_diff"] <= 1e-5
    members = json.loads(res["metadata"]["ensemble"])
    assert [m["step"] for m in members] == [300, 300] and [m["run"] for m in members] == ["run", "b"]
    nets = []
    for p in (d / "run" / "checkpoint.pt", tmp_path / "b" / "checkpoint.pt"):
        ck = torch.load(p, weights_only=False)
        n = QNet.from_spec(ck["learner"]["spec"])
        n.load_state_dict(ck["learner"]["q"])
        nets.append(n.eval())
    obs = np.random.default_rng(0).normal(size=(64, *nets[0].obs_shape)).astype(np.float32)
    with torch.no_grad():
        want = (nets[0](torch.as_tensor(obs)) + nets[1](torch.as_tensor(obs))).numpy() / 2
    got = ort.InferenceSession(str(tmp_path / "ens.onnx"), providers=["CPUExecutionProvider"]).run(None, {"obs": obs})[0]
    assert np.abs(got - want).max() < 1e-5, "the model is the members' mean Q"
    assert OnnxPolicy(tmp_path / "ens.onnx", rc).envelope is not None  # the members' shared envelope
    plain = Trainer(DqnConfig.from_dict(SMALL), tmp_path / "c", progress=False)  # no envelope
    plain.run()
    with pytest.raises(ConeracerError, match="speed_envelope"):
        export([d / "run" / "checkpoint.pt", tmp_path / "c" / "checkpoint.pt"], tmp_path / "bad.onnx")
    assert not (tmp_path / "bad.onnx").exists()


def test_the_car_refuses_an_exported_model_with_another_encoder(exported, rc):
    import onnx

    d, _ = exported
    m = onnx.load(str(d / "model.onnx"))
    for p in m.metadata_props:
        if p.key == "encoder":
            p.value = "bitmap/1"
    onnx.save(m, str(d / "wrong.onnx"))
    with pytest.raises(PolicyError, match="input shape"):
        OnnxPolicy(d / "wrong.onnx", rc)
    for p in m.metadata_props:
        if p.key == "encoder":
            p.value = "boundary/1"  # the old ordering: same shape, different meaning
    onnx.save(m, str(d / "wrong2.onnx"))
    with pytest.raises(PolicyError, match="expects encoder boundary/1, this car gives boundary/4"):
        OnnxPolicy(d / "wrong2.onnx", rc)


def test_eval_cli_prints_the_documented_json(exported, tmp_path):
    d, _ = exported
    track = tmp_path / "circle.csv"
    from hil.trackio import write_eufs_csv

    write_eufs_csv(circle_track(), track)
    track2 = tmp_path / "other" / "circle.csv"  # a second --tracks spec: its own group
    track2.parent.mkdir()
    write_eufs_csv(circle_track(), track2)
    out = subprocess.run([sys.executable, "-m", "training", "eval", "--model", str(d / "model.onnx"), "--tracks", str(track),
                          str(track2.parent), "--jobs", "2", "--json"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)
    for k in ("completion_rate", "mean_lap_time_s", "off_track", "cones_hit", "baseline", "per_track"):
        assert k in res
    for k in ("completion_rate", "mean_lap_time_s", "off_track", "cones_hit", "median_slam_pose_rmse_m"):
        assert k in res["baseline"]
    assert res["baseline"]["completion_rate"] == 1.0, "pure pursuit laps the wide circle"
    # SLAM in the closed loop: each drive's pose error against the truth, a median per policy
    pp = [r for r in res["per_track"] if r["policy"] == "pure-pursuit"]
    assert all(0.0 < r["slam_pose_rmse_m"] <= r["slam_pose_max_m"] for r in pp)
    assert res["baseline"]["median_slam_pose_rmse_m"] == pytest.approx(statistics.median(r["slam_pose_rmse_m"] for r in pp), abs=1e-4)
    assert res["tracks"] == 2 and len(res["per_track"]) == 4
    # per --tracks spec, each row tagged with its spec
    assert list(res["groups"]) == [str(track), str(track2.parent)]
    for spec, g in res["groups"].items():
        assert g["model"]["tracks"] == 1 and g["baseline"]["tracks"] == 1 and g["baseline"]["completion_rate"] == 1.0
        assert sorted(r["policy"] for r in res["per_track"] if r["group"] == spec) == ["onnx", "pure-pursuit"]


def test_select_ranks_completion_then_off_track_then_lap_time():
    from training.select import rank_key

    rows = [{"step": 1, "completed": 3, "off_track": 0, "mean_lap_time_s": 20.0},
            {"step": 2, "completed": 4, "off_track": 2, "mean_lap_time_s": 25.0},
            {"step": 3, "completed": 4, "off_track": 1, "mean_lap_time_s": 26.0},
            {"step": 4, "completed": 4, "off_track": 1, "mean_lap_time_s": 24.0},
            {"step": 5, "completed": 0, "off_track": 0, "mean_lap_time_s": None}]
    assert [r["step"] for r in sorted(rows, key=rank_key)] == [4, 3, 2, 1, 5]


def test_generated_track_specs_take_a_seed_range_below_trainings(rc):
    from edge.errors import ConeracerError
    from training.evaluate import TRAIN_SEED_BASE, resolve_tracks
    from training.select import DEFAULT_TRACKS, VALIDATION_SEED_BASE

    tracks, groups, _ = resolve_tracks(["generated:tight:2@50000", "generated:tight:1"], rc)
    assert [t.name for t in tracks] == ["tight-50000@0.3", "tight-50001@0.3", "tight-0@0.3"]
    assert groups == ["generated:tight:2@50000"] * 2 + ["generated:tight:1"]
    with pytest.raises(ConeracerError, match="training's"):
        resolve_tracks([f"generated:hard:2@{TRAIN_SEED_BASE - 1}"], rc)
    for bad in ("generated:hard:2@", "generated:hard:x", "generated:hard"):
        with pytest.raises(ConeracerError, match="generated:KIND:N@FIRST"):
            resolve_tracks([bad], rc)
    # validation seeds: clear of eval's 0..N-1 for any N an eval asks, and of training's
    assert 1000 < VALIDATION_SEED_BASE and all(f"@{VALIDATION_SEED_BASE}" in t for t in DEFAULT_TRACKS)


@pytest.mark.slow
def test_training_keeps_snapshots_and_select_exports_the_best_one(tmp_path, rc):
    """Every checkpoint leaves the policy in snapshots/; `coneracer select` drives each on the
    validation tracks and exports the chosen one (not simply the last)."""
    from pathlib import Path

    from hil.trackio import write_eufs_csv
    from training.select import rank_key, snapshots

    cfg = DqnConfig.from_dict({**SMALL, "checkpoint_every_steps": 100})
    Trainer(cfg, tmp_path / "run", progress=False).run()
    Trainer(DqnConfig.from_dict({**SMALL, "checkpoint_every_steps": 150, "seed": 1}), tmp_path / "run2", progress=False).run()
    steps = [s for s, _ in snapshots(tmp_path / "run")]
    assert steps == [100, 200, 300]
    assert [s for s, _ in snapshots(tmp_path / "run", every=2)] == [100, 300], "counted back from the last"
    assert [s for s, _ in snapshots(tmp_path / "run", from_step=200)] == [200, 300]
    snap = torch.load(tmp_path / "run" / "snapshots" / "step-000000200.pt", weights_only=False)
    assert set(snap) >= {"learner", "meta", "config", "step"} and "opt" not in snap["learner"], "the policy alone"
    track = tmp_path / "circle.csv"
    write_eufs_csv(circle_track(), track)
    out = subprocess.run([sys.executable, "-m", "training", "select", str(tmp_path / "run"), str(tmp_path / "run2"),
                          "--out", str(tmp_path / "best.onnx"), "--tracks", str(track), "--jobs", "1", "--json"],
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)
    assert [(Path(r["run"]).name, r["step"]) for r in res["snapshots"]] == [("run", s) for s in steps] + [("run2", 150), ("run2", 300)]
    assert all(r["tracks"] == 1 for r in res["snapshots"])
    assert res["chosen_step"] == min(res["snapshots"], key=rank_key)["step"]
    meta = OnnxPolicy(tmp_path / "best.onnx", rc).metadata
    assert meta["trained_steps"] == str(res["chosen_step"]) and "ensemble" not in meta
    assert json.loads(meta["selection"])["snapshots"] == 5 and json.loads(meta["selection"])["tracks"] == [str(track)]
    assert json.loads((tmp_path / "best.select.json").read_text())["chosen"] == res["chosen"]
    # --ensemble 2 at the same --out: the five snapshots come from the report (not driven again),
    # the mean of the two best is driven and exported
    out = subprocess.run([sys.executable, "-m", "training", "select", str(tmp_path / "run"), str(tmp_path / "run2"),
                          "--out", str(tmp_path / "best.onnx"), "--tracks", str(track), "--jobs", "1", "--ensemble", "2",
                          "--json"], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    ens = json.loads(out.stdout)
    assert all(r.get("reused") for r in ens["snapshots"]) and [r["completed"] for r in ens["snapshots"]] == [
        r["completed"] for r in res["snapshots"]]
    two = [r["snapshot"] for r in sorted(res["snapshots"], key=rank_key)[:2]]
    assert ens["ensemble"]["members"] == two and ens["ensemble"]["tracks"] == 1
    members = json.loads(OnnxPolicy(tmp_path / "best.onnx", rc).metadata["ensemble"])
    assert [m["file"] for m in members] == [Path(p).name for p in two]
    bad = subprocess.run([sys.executable, "-m", "training", "select", str(tmp_path), "--out", str(tmp_path / "x.onnx")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no snapshots/" in bad.stderr and "Traceback" not in bad.stderr


def test_cli_errors_are_one_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "training", "export", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "m.onnx")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "no such file" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run([sys.executable, "-m", "training", "train", "--config", "nope", "--out", str(tmp_path / "r")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "seed-report" in out.stderr
    out = subprocess.run([sys.executable, "-m", "training", "train", "--config", "circle", "--out", str(tmp_path / "r"),
                          "--resume", "--init", str(tmp_path / "other")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "use one" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run([sys.executable, "-m", "training", "eval", "--model", str(tmp_path / "m.onnx"), "--envelope", "fast"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "use model, off or an aggressiveness" in out.stderr and "Traceback" not in out.stderr


def test_the_shipped_model_fits_the_car_and_says_how_it_was_made(rc):
    """models/rc-1-10.onnx: loads in the car's runner, and its metadata names its training."""
    from hil.demo import default_policy, shipped_model

    path = shipped_model("rc-1-10")
    assert path is not None, "models/rc-1-10.onnx is shipped"
    pol = OnnxPolicy(path, rc)
    assert pol.metadata["config_name"] == "default" and int(pol.metadata["trained_steps"]) > 0
    assert float(pol.metadata["decision_period_s"]) == pytest.approx(0.05)
    assert pol.encoder.name == "boundary/4" and pol.envelope is not None, "trained under the speed envelope, which the car applies"
    assert pol.hinter is pol.envelope, "boundary/4's hint comes from the envelope's own planner call"
    # trained under map-pursuit/2, set to drive under /4 (`coneracer export MODEL --planner`, README)
    assert json.loads(pol.metadata["speed_envelope"])["id"] == "map-pursuit/2"
    assert pol.planner_id == pol.envelope.spec.id == "map-pursuit/4"
    from pathlib import Path

    assert Path(path).stat().st_size < 5_000_000
    assert default_policy("rc-1-10", "onnx") == ("onnx", path) == default_policy("rc-1-10")
    assert default_policy("ads-dv") == ("pure-pursuit", None), "no shipped ads-dv model: the demo drives pure pursuit"
    members = json.loads(pol.metadata["ensemble"])  # the mean of the run's best snapshots on validation tracks
    sel = json.loads(pol.metadata["selection"])
    assert len(members) == 5 and [m["step"] for m in members] == sel["steps"] and all("@50000" in t for t in sel["tracks"])


def test_the_expert_check_drives_the_demonstrations_round_a_wide_circle():
    """`python -m training.expert_check`: the pure pursuit expert rounded to the table and held
    50 ms laps the wide circle (and its JSON counts what it drove)."""
    from training.expert_check import expert_laps

    r = expert_laps(period=0.05, tracks="circle", episodes=1)
    assert r["laps"] == 1 and r["episodes"] == 1 and r["per_episode"][0]["lap"]
    assert r["actions"] == 15 * 7 and abs(r["period_s"] - 0.05) < 1e-9


def test_follow_check_measures_a_boundary_4_model_against_its_planner(tmp_path, rc):
    """training.follow_check: a boundary/4 model whose Q-values only read the planner's steering
    input (its weights pick the column nearest it) chooses the planner's column on nearly every
    moving decision; a model without the hint (bitmap/1) is refused, named; the rounded planner laps a hard track."""
    from edge.errors import ConeracerError
    from edge.policy.actions import ActionTable
    from edge.policy.encoder import make_encoder
    from hil.edge_loop import run_edge_direct
    from hil.generate import generate
    from tests.onnx_models import linear_q_model
    from training.follow_check import RoundedPlanner, follow

    table = ActionTable.for_profile(rc)
    enc = make_encoder("boundary/4", rc)
    d = enc.shape[0]
    # q_k = -(x_hint - s_k)^2 up to terms in x_hint alone: 2 s_k x_hint - s_k^2, x_hint = planner steer / steer_max
    s = table.steer_rad / rc.steering.max_rad
    w = np.zeros((d, len(table)), np.float32)
    w[d - 2] = 2.0 * s
    b = (-(s ** 2) + 1e-3 * (table.accel_mps2 == table.accel_mps2.max())).astype(np.float32)  # ties: full throttle
    spec = '{"aggressiveness": 0.35, "id": "map-pursuit/2"}'
    model = linear_q_model(tmp_path / "follow.onnx", rc, encoder="boundary/4", w=w, b=b, meta_over={"speed_envelope": spec})
    track = generate("hard", 0).scaled(rc.track.scale)
    r = follow(str(model), track, rc)
    assert r["decisions"] > 200 and r["same_column"] >= 0.95 * r["decisions"], r["same_column"] / r["decisions"]
    plain = linear_q_model(tmp_path / "bitmap.onnx", rc, encoder="bitmap/1")
    with pytest.raises(ConeracerError, match="carries no planner suggestion"):
        follow(str(plain), track, rc)
    assert run_edge_direct(track, rc, RoundedPlanner(rc), laps=1, seed=0).result["laps_completed"] == 1


def test_set_takes_toml_values_and_bare_words():
    """`--set KEY=VALUE` (training/cli.apply_overrides, through edge.runtime.config.parse_assignment)."""
    from edge.errors import ConeracerError
    from training.cli import apply_overrides

    cfg = apply_overrides(DqnConfig(), ["lr=0.002", "env.encoder=bitmap", "env.tracks = 'hard+tight'"])
    assert cfg.lr == 0.002 and cfg.env["encoder"] == "bitmap" and cfg.env["tracks"] == "hard+tight"
    with pytest.raises(ConeracerError, match=r"--set 'lr': use KEY=VALUE, e.g. env.encoder=bitmap"):
        apply_overrides(DqnConfig(), ["lr"])


def test_eval_hands_its_slam_settings_to_every_drive(monkeypatch):
    """evaluate._drive builds the car's core with the settings (not only the JSON that names them)."""
    import hil.edge_loop
    from training import evaluate

    seen = []

    class Stop(Exception):
        pass

    def fake(track, profile, policy, **kw):
        seen.append(kw["core_cfg"])
        raise Stop

    monkeypatch.setattr(hil.edge_loop, "run_edge_direct", fake)
    track = circle_track().scaled(0.3)
    with pytest.raises(Stop):
        evaluate._drive((track, "rc-1-10", "pure-pursuit", None, 1, 3, None, {"odometry_trapezoid": True}))
    assert seen[0].slam == {"odometry_trapezoid": True} and seen[0].seed == 3 and seen[0].laps == 1
