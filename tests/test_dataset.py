"""The expert dataset file: exact round trips, and refusal of truncated, corrupted, tampered or mismatched files."""

import dataclasses
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from agpnet_taichi.env import dataset as ds_mod
from agpnet_taichi.experiments.collect import collect_dataset
from agpnet_taichi.env.dataset import ARRAYS, load_dataset, write_dataset
from agpnet_taichi.io import config_dict
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.sim.observation import ObservationConfig
from agpnet_taichi.env.episode import Episode
from agpnet_taichi.experiments.rollout import run_episodes


def make_episode(rng, config: EnvConfig, length: int, seed: int, scenario: str = "random", policy: str = "snp",
                 done: bool = False) -> Episode:
    shape, pixels = config.observation.shape, config.observation.pixels
    return Episode(policy=policy, scenario=scenario, seed=seed,
                   observations=rng.uniform(-1, 1, (length, *shape)).astype(np.float32),
                   actions=rng.integers(0, pixels, (length, 2)).astype(np.int64),
                   rewards=rng.normal(size=length), poses=rng.normal(size=(length + 1, 3)),
                   trajectory=rng.normal(size=(3 * length, 3)), volume=float(rng.uniform(0, 1)),
                   height=float(rng.uniform(0, 0.1)), time=float(rng.uniform(10, 100)),
                   total_reward=float(rng.normal()), done=done, failed=False, truncated=not done,
                   volume_first=1.5, height_first=0.12)


@pytest.fixture
def config():
    """Explicit, not the defaults: a 128^2-cell view, 16^2 pixels."""
    return EnvConfig(max_actions=3, observation=ObservationConfig(view=(128, 128)))


@pytest.fixture
def episodes(rng, config):
    return [make_episode(rng, config, 3, 0), make_episode(rng, config, 1, 1, done=True),
            make_episode(rng, config, 2, 1000, scenario="edge")]


@pytest.fixture
def written(tmp_path, episodes, config):
    return write_dataset(tmp_path / "expert.npz", episodes, config, meta={"note": "test", "n": [1, 2]})


def rewrite(path: Path, change) -> None:
    """Rewrite the file with ``change(arrays, meta)`` applied and the digests recomputed (a well-formed file
    whose content is wrong, which only the table checks can catch)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays.pop("meta").tobytes())
    change(arrays, meta)
    meta["sha256"] = {k: ds_mod._digest(a) for k, a in arrays.items()}
    blob = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays, meta=blob)


def test_round_trip_is_exact(written, episodes, config):
    d = load_dataset(written, config)
    assert written.name == "expert.npz" and len(d) == 6 and d.episodes() == 3
    assert d.policy == "snp" and d.scenarios == ["random", "edge"] and d.user_meta == {"note": "test", "n": [1, 2]}
    for name, dtype in ARRAYS.items():
        assert getattr(d, name).dtype == dtype, name
    assert np.array_equal(d.observations, np.concatenate([e.observations for e in episodes]))
    assert np.array_equal(d.actions, np.concatenate([e.actions for e in episodes]))
    assert np.array_equal(d.rewards, np.concatenate([e.rewards for e in episodes]))
    assert d.episode.tolist() == [0, 0, 0, 1, 2, 2] and d.step.tolist() == [0, 1, 2, 0, 0, 1]
    assert d.episode_seed.tolist() == [0, 1, 1000] and d.episode_scenario.tolist() == [0, 0, 1]
    assert d.episode_length.tolist() == [3, 1, 2]
    for name, attr in (("volume", "volume"), ("height", "height"), ("time", "time"), ("reward", "total_reward"),
                       ("done", "done"), ("failed", "failed"), ("truncated", "truncated"),
                       ("volume_first", "volume_first"), ("height_first", "height_first")):
        assert getattr(d, f"episode_{name}").tolist() == [getattr(e, attr) for e in episodes], name
    k = d.episode_rows(2)
    assert np.array_equal(d.observations[k], episodes[2].observations)
    assert d.env_config() == config and d.config_dict == config_dict(config)
    assert d.meta["format"] == "agpnet-dataset" and d.meta["format_version"] == 1
    assert d.meta["counts"]["steps"] == 6 and d.meta["counts"]["per_scenario"] == {"random": 2, "edge": 1}


def test_truncated_file_refused(written):
    data = written.read_bytes()
    written.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="expert.npz: not a readable .npz dataset"):
        load_dataset(written)


def test_not_a_zip_refused(tmp_path):
    p = tmp_path / "junk.npz"
    p.write_bytes(b"definitely not a zip file" * 10)
    with pytest.raises(ValueError, match="junk.npz: not a readable .npz dataset"):
        load_dataset(p)
    with pytest.raises(ValueError, match="no such dataset file"):
        load_dataset(tmp_path / "absent.npz")


def test_flipped_byte_in_stored_data_refused(written):
    with zipfile.ZipFile(written) as z:
        info = z.getinfo("observations.npy")
    data = bytearray(written.read_bytes())
    # The member's data follows its 30-byte local header, its name and its extra field.
    name_len = int.from_bytes(data[info.header_offset + 26: info.header_offset + 28], "little")
    extra_len = int.from_bytes(data[info.header_offset + 28: info.header_offset + 30], "little")
    start = info.header_offset + 30 + name_len + extra_len
    data[start + info.compress_size // 2] ^= 0x10
    written.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="expert.npz: not a readable .npz dataset \\(truncated or corrupted"):
        load_dataset(written)


def test_tampered_array_fails_its_checksum(written):
    with np.load(written) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["rewards"][1] += 1e-9
    with open(written, "wb") as f:
        np.savez_compressed(f, **arrays)
    with pytest.raises(ValueError, match="array 'rewards' does not match its SHA-256 digest"):
        load_dataset(written)


def test_config_mismatch_names_the_field(written, config):
    other = dataclasses.replace(config, observation=ObservationConfig(view=(64, 64)))
    with pytest.raises(ValueError, match=r"observation\.view: file \(128, 128\), expected \(64, 64\)"):
        load_dataset(written, other)
    with pytest.raises(ValueError, match=r"max_actions: file 3, expected 40"):
        load_dataset(written, dataclasses.replace(config, max_actions=40))
    blade = config.sim.machine.blade
    deep = dataclasses.replace(config, sim=config.sim.with_(machine=dataclasses.replace(
        config.sim.machine, blade=dataclasses.replace(blade, width=blade.width + 0.5))))
    with pytest.raises(ValueError, match=re.escape(f"sim.machine.blade.width: file {blade.width!r}, "
                                                   f"expected {blade.width + 0.5!r}")):
        load_dataset(written, deep)


@pytest.mark.parametrize("change, message", [
    (lambda a, m: m.update(format="other"), "format must be 'agpnet-dataset'"),
    (lambda a, m: m.update(format_version=2), "format_version 2 is not supported"),
    (lambda a, m: a.pop("step"), r"missing arrays \['step'\]"),
    (lambda a, m: a.update(extra=np.zeros(1)), r"unexpected arrays \['extra'\]"),
    (lambda a, m: a.update(episode_length=np.array([3, 1, 3])), "episode_length must be >= 1 and sum to N"),
    (lambda a, m: a.update(step=a["step"][::-1].copy()), "episode and step must number the rows"),
    (lambda a, m: a.update(actions=a["actions"][:, :1].copy()), r"actions must have shape \(N, 2\)"),
    (lambda a, m: a.update(rewards=a["rewards"].astype(np.float32)), "'rewards' must be float64"),
    (lambda a, m: a.update(episode_scenario=np.array([0, 0, 5])), "episode_scenario must index"),
    (lambda a, m: m["counts"].update(steps=7), "meta counts"),
])
def test_inconsistent_files_refused(written, change, message):
    rewrite(written, change)
    with pytest.raises(ValueError, match=message):
        load_dataset(written)


def test_bad_input_refused_before_writing(tmp_path, episodes, config, rng):
    out = tmp_path / "x.npz"
    with pytest.raises(ValueError, match="episodes must hold at least one Episode"):
        write_dataset(out, [], config)
    wrong = make_episode(rng, dataclasses.replace(config, observation=ObservationConfig(view=(64, 64))), 2, 0)
    with pytest.raises(ValueError, match=r"episodes\[1\]\.observations must have shape"):
        write_dataset(out, [episodes[0], wrong], config)
    short = make_episode(rng, config, 2, 0)
    short.rewards = short.rewards[:1]
    with pytest.raises(ValueError, match=r"episodes\[0\]\.rewards must be floats of shape \(T,\)"):
        write_dataset(out, [short], config)
    far = make_episode(rng, config, 2, 0)
    far.actions[0, 0] = config.observation.pixels
    with pytest.raises(ValueError, match=r"episodes\[0\]\.actions must be pixel indices in \[0, 256\)"):
        write_dataset(out, [far], config)
    with pytest.raises(ValueError, match="episodes must all come from one policy"):
        write_dataset(out, [episodes[0], make_episode(rng, config, 1, 0, policy="random")], config)
    with pytest.raises(ValueError, match=r"meta\.a must be JSON-serializable"):
        write_dataset(out, episodes, config, meta={"a": object()})
    with pytest.raises(ValueError, match="config must be an EnvConfig"):
        write_dataset(out, episodes, None)
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_keeps_the_good_file(written, episodes, config, monkeypatch):
    good = written.read_bytes()

    def failing(f, **arrays):
        f.write(b"PK\x03\x04 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(ds_mod.np, "savez_compressed", failing)
    with pytest.raises(OSError, match="disk full"):
        write_dataset(written, episodes[:1], config)
    monkeypatch.undo()
    assert written.read_bytes() == good
    assert [p.name for p in written.parent.iterdir()] == ["expert.npz"]  # no temporary file left
    assert load_dataset(written, config).episodes() == 3


def test_collect_small_light(tmp_path):
    config = EnvConfig(max_actions=3)
    out = collect_dataset("snp", ["random", "edge"], 1, seed=5, config=config, backend="light", arch="cpu",
                          out=tmp_path / "snp.npz")
    d = load_dataset(out, config)
    assert d.policy == "snp" and d.scenarios == ["random", "edge"] and d.episodes() == 2
    assert d.episode_seed.tolist() == [5, 1005] and d.episode_scenario.tolist() == [0, 1]
    assert 2 <= len(d) <= 6 and d.observations.shape[1:] == config.observation.shape  # 1-3 actions each
    assert d.user_meta["collect"]["backend"] == "light"
    again = run_episodes("snp", "edge", 1, seed=1005, config=config, backend="light", arch="cpu")[0]
    rows = d.episode_rows(1)
    assert np.array_equal(d.observations[rows], again.observations) and np.array_equal(d.actions[rows], again.actions)
    with pytest.raises(ValueError, match="out must be a file path"):
        collect_dataset("snp", "random", 1, config=config, backend="light", out=tmp_path)
    with pytest.raises(ValueError, match="scenarios must be one or more distinct names"):
        collect_dataset("snp", ["nowhere"], 1, config=config, out=tmp_path / "bad.npz")
    with pytest.raises(ValueError, match=r"episodes must be an integer in \[1, 1000\]"):
        collect_dataset("snp", "random", 0, config=config, out=tmp_path / "bad.npz")


def test_a_config_stored_before_the_end_penalty_reads_as_l_u_zero():
    """Files written before ``reward.unfinished`` existed were made without the penalty: they read as l_u = 0."""
    from agpnet_taichi.io import ADDED_FIELDS, config_difference, config_from_dict

    assert ADDED_FIELDS == {"reward.unfinished": 0.0}
    old = config_dict(EnvConfig())
    del old["reward"]["unfinished"]
    rebuilt = config_from_dict(EnvConfig, old, "config")
    assert rebuilt.reward.unfinished == 0.0
    assert config_difference(old, config_dict(rebuilt)) is None
    assert "reward.unfinished: file 0.0, expected 5.0" in config_difference(old, config_dict(EnvConfig()))
    del old["reward"]["failed"]  # any other missing field is still an error
    assert config_difference(old, config_dict(rebuilt)).startswith("reward.failed: missing in the file")
