"""Sessions (record, save atomically, load and validate) and the sim-versus-real comparison."""

import dataclasses
import json
import math
import os

import numpy as np
import pytest
from agpnet_taichi.policies import make_policy

from agpnet_taichi import SimConfig
from agpnet_taichi.cli import main
from agpnet_taichi.env import EnvConfig, GradingEnv
from agpnet_taichi.hardware import compare as cmp
from agpnet_taichi.hardware.session import (
    SessionRecorder,
    load_session,
    save_session,
)
from agpnet_taichi.sim.observation import ObservationConfig
from agpnet_taichi.env.scenarios import ScenarioConfig

PNG = b"\x89PNG\r\n\x1a\n"
STEPS = 3


@pytest.fixture(scope="module")
def config():
    """The 1:9 prototype on a 0.96 m x 0.64 m site of 2 cm cells (32 x 48)."""
    return EnvConfig(sim=SimConfig.prototype(shape=(32, 48), cell_size=0.02), scenario=ScenarioConfig.prototype(),
                     observation=ObservationConfig(view=(16, 16), downsample_log2=2), max_actions=STEPS)


def record(config, path, backend="light", with_legs=True):
    """An SnP episode on the light backend, recorded as if measured: actions, legs, poses, maps, timestamps."""
    env = GradingEnv("edge", config, backend=backend, arch="cpu")
    obs, _ = env.reset(seed=3)
    policy = make_policy("snp", config, 0)
    rec = SessionRecorder(path, config, target=env.sim.target()[0], user={"source": "test"})
    t = 100.0
    rec.pose(t, env.core.pose[0])
    rec.height_map(t + 0.01, env.sim.heights()[0])
    for _ in range(STEPS):
        t += 1.0
        action = np.asarray(policy.act(obs[None]))[0]
        rec.begin_step(t, action)
        obs, _, terminated, truncated, info = env.step(action)
        for k, (_, start, end, down) in enumerate(info["legs"]):
            if with_legs:
                rec.leg(start, end, down)
            rec.command(t + 0.1 * k, 0.1 * k, -0.1 * k, 0.0)
        rec.end_step()
        rec.pose(t + 0.8, env.core.pose[0])
        rec.height_map(t + 0.9, env.sim.heights()[0])
        if terminated or truncated:
            break
    return rec, env


@pytest.fixture(scope="module")
def session_file(config, tmp_path_factory):
    rec, _ = record(config, tmp_path_factory.mktemp("s") / "run.npz")
    return rec.save()


# ---- metrics on hand-made maps -----------------------------------------------------------------------------


def test_metrics_on_tiny_maps():
    real = np.zeros((2, 2))
    sim = np.array([[0.0, 0.1], [0.0, 0.0]])
    assert cmp.rmse(sim, real) == pytest.approx(math.sqrt(0.01 / 4))
    assert cmp.mae(sim, real) == pytest.approx(0.025)
    assert cmp.bias(sim, real) == pytest.approx(0.025) and cmp.bias(real, sim) == pytest.approx(-0.025)
    assert cmp.p95(sim, real) == pytest.approx(np.percentile([0, 0, 0, 0.1], 95))
    assert cmp.p95(np.arange(101.0)[None], np.zeros((1, 101))) == pytest.approx(95.0)
    # graded: |h - 0| <= 0.01: sim has 3 graded cells, real 4 -> 3 / 4
    assert cmp.graded_iou(sim, real, 0.0, 0.01) == pytest.approx(0.75)
    assert cmp.graded_iou(sim + 1, real + 1, 0.0, 0.01) == 1.0  # neither graded: they agree
    assert cmp.volume_above(sim, 0.0, 0.5) == pytest.approx(0.1 * 0.25)
    m = cmp.map_metrics(sim, real, 0.0, 0.5, 0.01)
    assert m["volume_diff"] == pytest.approx(0.025) and m["total_volume_diff"] == pytest.approx(0.025)
    with pytest.raises(ValueError, match="one shape"):
        cmp.rmse(np.zeros((2, 2)), np.zeros((2, 3)))


def test_chamfer_of_shifted_planes_is_the_shift():
    plane = np.full((6, 7), 0.3)
    assert cmp.chamfer(plane + 0.004, plane, cell_size=0.02) == pytest.approx(0.004)
    assert cmp.chamfer(plane, plane, cell_size=0.02) == 0.0
    # one cell raised by 1 m: its point is 1 m above its partner; the partner's nearest is a neighbour, 2 cm away
    bump = plane.copy()
    bump[3, 3] += 1.0
    assert cmp.chamfer(bump, plane, 0.02) == pytest.approx(0.5 * (1.0 + 0.02) / plane.size)


# ---- sessions ----------------------------------------------------------------------------------------------


def test_round_trip(session_file, config):
    s = load_session(session_file)
    assert s.config == config and s.steps == STEPS and len(s.maps) == STEPS + 1
    assert s.maps.dtype == np.float32 and s.maps.shape[1:] == config.sim.shape
    assert list(s.map_after) == list(range(STEPS + 1)) and list(s.pose_after) == list(range(STEPS + 1))
    assert len(s.leg_step) == 6 * STEPS and s.meta["user"] == {"source": "test"}
    again = save_session(session_file.parent / "copy.npz", s)
    t = load_session(again)
    for name, a in s.arrays().items():
        np.testing.assert_array_equal(getattr(t, name), a)


def test_cut_short_or_flipped_is_refused(session_file, tmp_path):
    data = session_file.read_bytes()
    cut = tmp_path / "cut.npz"
    for n in (len(data) // 2, len(data) - 10, 30):
        cut.write_bytes(data[:n])
        with pytest.raises(ValueError, match="cut.npz"):
            load_session(cut)
    flipped = tmp_path / "flip.npz"
    for pos in (len(data) // 3, len(data) // 2, 2 * len(data) // 3):
        b = bytearray(data)
        b[pos] ^= 0xFF
        flipped.write_bytes(bytes(b))
        with pytest.raises(ValueError, match="flip.npz"):
            load_session(flipped)
    with pytest.raises(ValueError, match="no such session"):
        load_session(tmp_path / "missing.npz")


def test_bad_streams_are_refused(session_file, tmp_path):
    s = load_session(session_file)
    times = s.map_time.copy()
    times[2] = times[1]
    with pytest.raises(ValueError, match="map_time must increase"):
        save_session(tmp_path / "a.npz", dataclasses.replace(s, map_time=times))
    with pytest.raises(ValueError, match="no height map"):
        save_session(tmp_path / "b.npz", dataclasses.replace(s, maps=s.maps[:0], map_time=s.map_time[:0],
                                                             map_after=s.map_after[:0]))
    # written by hand (past save_session's checks): load_session refuses it too, naming the file
    arrays = {k: v for k, v in s.arrays().items()}
    arrays["pose_time"] = arrays["pose_time"][::-1].copy()
    from agpnet_taichi.hardware import session as mod

    meta = dict(s.meta, sha256={k: mod._digest(v) for k, v in arrays.items()})
    path = tmp_path / "hand.npz"
    np.savez_compressed(path, **arrays, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    with pytest.raises(ValueError, match="hand.npz: pose_time must increase"):
        load_session(path)
    rec = SessionRecorder(tmp_path / "c.npz", SimConfig.prototype(shape=(8, 8)))
    rec.height_map(1.0, np.zeros((8, 8)))
    with pytest.raises(ValueError, match="must increase"):
        rec.height_map(1.0, np.zeros((8, 8)))
    with pytest.raises(ValueError, match="shape"):
        rec.height_map(2.0, np.zeros((8, 9)))
    with pytest.raises(ValueError, match="no height map"):
        SessionRecorder(tmp_path / "d.npz", SimConfig.prototype(shape=(8, 8))).save()
    assert not (tmp_path / "d.npz").exists()


def test_atomic_save(session_file, tmp_path, monkeypatch):
    path = tmp_path / "s.npz"
    path.write_bytes(session_file.read_bytes())
    before = path.read_bytes()
    s = load_session(path)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        save_session(path, s)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["s.npz"]  # no temporary file left


# ---- comparison --------------------------------------------------------------------------------------------


def test_compare_same_backend_is_exact_other_differs(session_file):
    result = cmp.compare_session(session_file, backends=("light", "taichi"), arch="cpu")
    light, taichi = result.backends["light"], result.backends["taichi"]
    assert light.steps == taichi.steps == list(range(1, STEPS + 1)) and result.target == "session"
    for m in light.metrics:
        assert m["rmse"] == m["mae"] == m["bias"] == m["p95"] == m["chamfer"] == 0.0
        assert m["volume_diff"] == 0.0 and m["iou"] == 1.0
    for m in taichi.metrics:
        assert all(math.isfinite(v) for v in m.values())
    assert taichi.overall["rmse"] > 0  # the backends differ
    again = cmp.compare_session(session_file, backends=("light", "taichi"), arch="cpu")
    assert again.to_dict() == result.to_dict()  # deterministic
    md = cmp.to_markdown(result)
    assert "### light" in md and "### taichi" in md and "| overall |" in md


def test_actions_without_legs_are_planned(config, tmp_path):
    """A session of actions only (no legs): the planner gives the same legs from the measured poses."""
    rec, _ = record(config, tmp_path / "actions.npz", with_legs=False)
    result = cmp.compare_session(rec.save(), backends="light")
    assert [m["rmse"] for m in result.backends["light"].metrics] == [0.0] * STEPS


def test_cli_writes_json_and_png(session_file, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["compare", str(session_file), "--backend", "light", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| step | rmse (mm)" in printed and "| overall |" in printed
    report = json.loads((out / "compare.json").read_text())
    assert report["backends"]["light"]["overall"]["rmse"] == 0.0 and report["metrics"][0] == "rmse"
    assert (out / "compare.png").read_bytes()[:8] == PNG
    with pytest.raises(SystemExit):
        main(["compare", str(tmp_path / "nothing.npz"), "--out", str(out)])
