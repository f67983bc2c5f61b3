"""The uncertainty study through the whole pipeline: ``NoiseConfig`` (validated, JSON, wrapping), rollouts and
evaluations under noise (independent of the batch, recorded in the meta), datasets collected under noise, rl
trained under noise (run config, checkpoint, resume), ``agpnet reproduce noise`` at its smallest size, and bad
input refused, naming the flag, before anything is written. Light backend, tiny configs."""

import json
import math

import numpy as np
import pytest

from agpnet_taichi.experiments import reproduce
from agpnet_taichi.cli import main
from agpnet_taichi.experiments.collect import collect_dataset
from agpnet_taichi.env.dataset import dataset_noise, load_dataset
from agpnet_taichi.env import EnvConfig, GradingEnv, GradingVectorEnv
from agpnet_taichi.experiments.evaluate import Evaluation, evaluate, paired, read_json, to_markdown
from agpnet_taichi.policies.checkpoint import load_checkpoint
from agpnet_taichi.experiments.rollout import run_episodes
from agpnet_taichi.env.uncertainty import (NO_NOISE, HeightNoise, NoiseConfig, PoseNoise, VectorHeightNoise,
                                           VectorPoseNoise)

MAX_ACTIONS = 4
CFG = EnvConfig(max_actions=MAX_ACTIONS)
LIGHT = ["--backend", "light", "--arch", "cpu", "--max-actions", str(MAX_ACTIONS)]
RL = ["--num-envs", "2", "--num-steps", "4", "--num-minibatches", "2", "--update-epochs", "1", *LIGHT]
NOISE = NoiseConfig(pose_sigma_xy=0.3, pose_sigma_yaw_deg=5.0, height_sigma=0.03, hole_rate=0.1)
FLAGS = ["--pose-noise", "0.3", "5", "--height-noise", "0.03", "0.1"]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --- NoiseConfig ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, match", [
    ({"pose_sigma_xy": -0.1}, r"pose_sigma_xy \(--pose-noise SIGMA_XY\) must be a finite number >= 0"),
    ({"pose_sigma_yaw_deg": math.nan}, r"pose_sigma_yaw_deg \(--pose-noise SIGMA_YAW_DEG\)"),
    ({"height_sigma": math.inf}, r"height_sigma \(--height-noise SIGMA\) must be a finite number"),
    ({"hole_rate": 1.0}, r"hole_rate \(--height-noise HOLE_RATE\) must be in \[0, 1\)"),
    ({"hole_rate": -0.5}, r"hole_rate \(--height-noise HOLE_RATE\) must be a finite number >= 0"),
    ({"height_sigma": True}, r"height_sigma"),
    ({"height_sigma": "0.1"}, r"height_sigma"),
])
def test_noise_config_refuses_bad_levels_naming_field_and_flag(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NoiseConfig(**kwargs)


def test_noise_config_json_flags_scaling_and_wrapping():
    assert NoiseConfig.from_dict(NOISE.to_dict()) == NOISE
    assert json.loads(json.dumps(NOISE.to_dict())) == NOISE.to_dict()
    assert NoiseConfig.from_dict(None) == NO_NOISE and not NO_NOISE.active
    with pytest.raises(ValueError, match="does not know"):
        NoiseConfig.from_dict({"pose_sigma": 1.0})
    assert NOISE.flags() == ["--pose-noise", "--height-noise"]
    assert NoiseConfig(height_sigma=0.01).flags() == ["--height-noise"]
    assert NOISE.scaled(0) == NO_NOISE and NOISE.scaled(2).pose_sigma_xy == pytest.approx(0.6)
    assert NoiseConfig(hole_rate=0.6).scaled(3).hole_rate < 1  # capped: every level stays valid
    assert "no noise" == NO_NOISE.describe() and "holes 10 %" in NOISE.describe()
    env = GradingEnv("init", CFG, backend="light")
    assert NO_NOISE.wrap(env) is env
    wrapped = NOISE.wrap(env)  # the depth noise goes on what the pose wrapper observes: outside it
    assert isinstance(wrapped, HeightNoise) and isinstance(wrapped.env, PoseNoise)
    venv = GradingVectorEnv(2, "init", CFG, backend="light")
    assert NO_NOISE.wrap_vector(venv) is venv
    vw = NOISE.wrap_vector(venv)
    assert isinstance(vw, VectorHeightNoise) and isinstance(vw.env, VectorPoseNoise) and vw.unwrapped is venv


def test_the_combined_vector_wrapper_equals_the_combined_single_ones():
    venv = NOISE.wrap_vector(GradingVectorEnv(2, "edge", CFG, backend="light"))
    singles = [NOISE.wrap(GradingEnv("edge", CFG, backend="light")) for _ in range(2)]
    obs, _ = venv.reset(seed=11)
    assert all(np.array_equal(obs[i], e.reset(seed=11 + i)[0]) for i, e in enumerate(singles))
    for action in ([40, 60], [300, 200]):
        obs, reward, *_ = venv.step(np.tile(action, (2, 1)))
        for i, e in enumerate(singles):
            o, r, *_ = e.step(np.array(action))
            assert np.array_equal(obs[i], o) and r == reward[i]


def test_a_masked_reset_leaves_the_other_envs_noise_alone():
    """A masked reset draws new noise for the envs it resets only: the others keep their belief and their
    observation, as a single env that is not reset would (what makes rollouts under noise independent of B)."""
    venv = NOISE.wrap_vector(GradingVectorEnv(3, "init", CFG, backend="light", autoreset_mode="disabled"))
    venv.reset(seed=0)
    obs, *_ = venv.step(np.tile([100, 120], (3, 1)))
    core = venv.unwrapped.core
    belief = core.belief_error.copy()
    mask = np.array([False, True, False])
    again, _ = venv.reset(seed=[None, 9, None], options={"reset_mask": mask})
    assert np.array_equal(again[[0, 2]], obs[[0, 2]]) and np.array_equal(core.belief_error[[0, 2]], belief[[0, 2]])
    single = NOISE.wrap(GradingEnv("init", CFG, backend="light"))
    assert np.array_equal(again[1], single.reset(seed=9)[0])


def test_vector_wrappers_save_and_restore_their_draws():
    venv = NOISE.wrap_vector(GradingVectorEnv(2, "init", CFG, backend="light", autoreset_mode="same_step"))
    venv.reset(seed=3)
    venv.step(np.tile([100, 120], (2, 1)))
    state = venv.save_state()
    first = [venv.step(np.tile(a, (2, 1)))[:2] for a in ([200, 220], [150, 90])]
    venv.restore_state(state)
    second = [venv.step(np.tile(a, (2, 1)))[:2] for a in ([200, 220], [150, 90])]
    for (o1, r1), (o2, r2) in zip(first, second):
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2)


# --- rollouts, evaluations, datasets ---------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["light", "taichi"])
def test_rollouts_under_noise_do_not_depend_on_the_batch(backend):
    """Episode k's noise comes from its reset seed: 1 or 3 slots give the same episodes, unlike the clean ones.
    Both backends take noise (it lives in the core's belief and the observation, above the simulator)."""
    episodes = 3 if backend == "light" else 2
    a = run_episodes("snp", "init", episodes, seed=5, config=CFG, backend=backend, arch="cpu", num_envs=1,
                     noise=NOISE)
    b = run_episodes("snp", "init", episodes, seed=5, config=CFG, backend=backend, arch="cpu", num_envs=episodes,
                     noise=NOISE)
    clean = run_episodes("snp", "init", episodes, seed=5, config=CFG, backend=backend, arch="cpu")
    for x, y, c in zip(a, b, clean):
        assert np.array_equal(x.observations, y.observations) and np.array_equal(x.actions, y.actions)
        assert x.total_reward == y.total_reward and np.array_equal(x.poses, y.poses)
        assert not np.array_equal(x.observations[0], c.observations[0])  # the policy saw the noisy view
        assert np.array_equal(x.poses[0], c.poses[0])  # from the same true start


def test_evaluate_records_the_noise_and_paired_refuses_to_pool_other_noise():
    clean = evaluate(["snp"], ["init"], 2, seed=0, config=CFG, backend="light", arch="cpu")
    assert "noise" not in clean.meta and "trained_noise" not in clean.meta  # clean files as before
    noisy = evaluate(["snp", "greedy"], ["init"], 2, seed=0, config=CFG, backend="light", arch="cpu", noise=NOISE)
    assert NoiseConfig.from_dict(noisy.meta["noise"]) == NOISE
    assert noisy.meta["trained_noise"] == {"snp": None, "greedy": None}
    assert "Under noise: pose 0.3 m / 5°" in to_markdown(noisy)
    assert noisy.table["snp"]["init"] != clean.table["snp"]["init"]
    with pytest.raises(ValueError, match="noise of evaluation 0"):
        paired([noisy, Evaluation(clean.table, {**clean.meta, "seed": 2}, values=clean.values)], "snp")
    assert "greedy" in paired([noisy], "snp")


def test_dagger_under_noise_labels_from_the_true_state(tmp_path):
    """The expert labels what the learner saw through the noise from the true state (a privileged expert): the
    labels are its actions on the episode's true observations, while the dataset keeps the noisy ones."""
    from agpnet_taichi.policies import SnPPolicy

    path = collect_dataset("random", ["init"], 2, seed=0, config=CFG, backend="light", arch="cpu",
                           out=tmp_path / "d.npz", label="snp", noise=NOISE)
    data = load_dataset(path)
    eps = run_episodes("random", "init", 2, seed=0, config=CFG, backend="light", arch="cpu", noise=NOISE,
                       record_true=True)
    true = np.concatenate([e.true_observations for e in eps])
    assert np.array_equal(data.observations, np.concatenate([e.observations for e in eps]))
    assert not np.array_equal(true, data.observations)
    assert np.array_equal(data.actions, SnPPolicy(CFG).act(true))
    clean = run_episodes("random", "init", 2, seed=0, config=CFG, backend="light", arch="cpu", record_true=True)
    assert all(np.array_equal(e.true_observations, e.observations) for e in clean)  # no noise: the same


def test_collect_under_noise_records_it(tmp_path):
    path = collect_dataset("snp", ["edge"], 2, seed=0, config=CFG, backend="light", arch="cpu",
                           out=tmp_path / "d.npz", noise=NOISE)
    data = load_dataset(path, CFG)
    assert dataset_noise(data) == NOISE and data.user_meta["collect"]["noise"] == NOISE.to_dict()
    clean = run_episodes("snp", "edge", 2, seed=0, config=CFG, backend="light", arch="cpu")
    assert not np.array_equal(data.observations[0], clean[0].observations[0])  # the noisy view is the one kept
    assert main(["collect", "--policy", "random", "--label", "snp", "--scenario", "init", "--episodes", "1",
                 "--out", str(tmp_path / "c.npz"), "--height-noise", "0.02", "0.05", *LIGHT]) == 0
    assert dataset_noise(load_dataset(tmp_path / "c.npz")) == NoiseConfig(height_sigma=0.02, hole_rate=0.05)


def test_rl_trains_under_noise_records_it_and_resumes_exactly(tmp_path, capsys):
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    assert main(["train", "--algo", "rl", "--total-steps", "16", "--out", str(straight), *RL, *FLAGS]) == 0
    assert json.loads((straight / "config.json").read_text())["train"]["noise"] == NOISE.to_dict()
    net, meta = load_checkpoint(straight / "checkpoint.pt", CFG)
    assert meta["user"]["noise"] == {"env": NOISE.to_dict(), "datasets": []}
    # killed after the first update and resumed: the same weights (the noise's draws and beliefs restored too)
    base = ["train", "--algo", "rl", "--total-steps", "16", "--out", str(stopped), "--checkpoint-every", "1", *RL,
            *FLAGS]
    assert main([*base, "--stop-after", "1"]) == 0 and main([*base, "--resume"]) == 0
    assert load_checkpoint(stopped / "checkpoint.pt")[1]["sha256"] == meta["sha256"]
    with pytest.raises(SystemExit):  # resuming under other noise is another run
        main([*base[:-len(FLAGS)], "--resume"])
    assert "train.noise" in capsys.readouterr().err
    # evaluating it under other noise than it learned under is allowed, and both are recorded
    ckpt = str(straight / "checkpoint.pt")
    ev = evaluate([ckpt], ["init"], 1, config=CFG, backend="light", arch="cpu", noise=NoiseConfig(height_sigma=0.05))
    assert ev.meta["noise"] == NoiseConfig(height_sigma=0.05).to_dict()
    assert ev.meta["trained_noise"] == {ckpt: {"env": NOISE.to_dict(), "datasets": []}}
    clean = evaluate([ckpt], ["init"], 1, config=CFG, backend="light", arch="cpu")
    assert clean.meta["noise"] == NO_NOISE.to_dict() and clean.meta["trained_noise"][ckpt]["env"] == NOISE.to_dict()
    json_path = tmp_path / "e.json"
    assert main(["evaluate", "--policy", ckpt, "--scenario", "init", "--episodes", "1", "--json", str(json_path),
                 "--pose-noise", "0.1", "2", *LIGHT]) == 0
    assert read_json(json_path).meta["noise"] == NoiseConfig(0.1, 2.0).to_dict()


# --- bad input -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, words", [
    (["evaluate", "--policy", "snp", "--pose-noise", "-0.1", "2"], ["--pose-noise", "finite number >= 0"]),
    (["evaluate", "--policy", "snp", "--pose-noise", "0.1", "nan"], ["--pose-noise", "finite number >= 0"]),
    (["evaluate", "--policy", "snp", "--height-noise", "inf", "0.1"], ["--height-noise", "finite number >= 0"]),
    (["evaluate", "--policy", "snp", "--height-noise", "0.01", "1"], ["--height-noise HOLE_RATE", "[0, 1)"]),
    (["evaluate", "--policy", "snp", "--height-noise", "0.01"], ["--height-noise", "expected 2 arguments"]),
    (["collect", "--out", "OUT/d.npz", "--height-noise", "0.01", "1.5"], ["--height-noise HOLE_RATE"]),
    (["train", "--algo", "bc", "--total-steps", "2", "--out", "OUT/run", "--pose-noise", "0.1", "2"],
     ["--pose-noise", "bc steps no env", "agpnet collect --pose-noise"]),
    (["train", "--algo", "rl+res", "--total-steps", "8", "--out", "OUT/run", "--height-noise", "0.01", "0"],
     ["--height-noise", "rl+res cannot train under noise"]),
    (["train", "--algo", "rl", "--total-steps", "8", "--out", "OUT/run", "--pose-noise", "0.1", "-2"],
     ["--pose-noise", "finite number >= 0"]),
    (["reproduce", "table", "--out", "OUT", "--algos", "rl+res", "--pose-noise", "0.1", "1"],
     ["--pose-noise", "rl+res cannot train under noise"]),
    (["reproduce", "noise", "--out", "OUT", "--pose-noise", "0", "0"], ["the study needs some noise"]),
    (["reproduce", "noise", "--out", "OUT", "--height-noise", "0.01", "1"], ["--height-noise HOLE_RATE"]),
    (["reproduce", "noise", "--out", "OUT", "--levels", "-1"], ["--levels", "finite number >= 0"]),
])
def test_bad_noise_input_is_refused_naming_the_flag_before_anything_runs(tmp_path, capsys, argv, words):
    argv = [a.replace("OUT", str(tmp_path / "out")) for a in argv]
    light = LIGHT if argv[0] != "reproduce" or argv[1] != "noise" else ["--backend", "light", "--arch", "cpu"]
    if argv[0] == "train" and "bc" in argv[2].split("+"):  # a dataset that does not exist: the noise is named first
        argv += ["--dataset", str(tmp_path / "none.npz")]
    with pytest.raises(SystemExit) as exc:
        main([*argv, *light])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for word in words:
        assert word in err
    assert not (tmp_path / "out").exists()  # nothing written


# --- agpnet reproduce noise ------------------------------------------------------------------------------------


def test_reproduce_noise_at_its_smallest(tmp_path, capsys):
    out = tmp_path / "study"
    argv = ["reproduce", "noise", "--out", str(out), "--scenario", "init", "--episodes", "2", "--dagger-episodes", "2",
            "--expert-episodes", "1", "--finetune-steps", "2", "--levels", "2", "--backend", "light", "--arch", "cpu",
            *FLAGS]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    for name in ("noise.md", "noise.json", "noise.csv", "noise.png"):
        assert f"wrote: {out / name}" in printed
    assert (out / "noise.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((out / "noise.json").read_text())
    meta = data["meta"]
    assert meta["levels"] == [0.0, 1.0, 2.0] and NoiseConfig.from_dict(meta["noise"]) == NOISE
    names = [f"{p}@{lv:g}" for lv in (0, 1, 2) for p in reproduce.NOISE_POLICIES]
    assert meta["policies"] == names and all(n in data for n in names)
    assert meta["entries"]["agpnet@2"]["noise"] == NOISE.scaled(2).to_dict()
    assert meta["trained_noise"]["agpnet_dagger"]["datasets"] == [NO_NOISE.to_dict(), NOISE.to_dict()]
    assert set(meta["paired"]) == {"noisy: against agpnet", "clean: against agpnet",
                                   "noise effect: noisy against clean"}
    assert meta["paired"]["noise effect: noisy against clean"]["snp"]["init"]["n"] == 2
    md = (out / "noise.md").read_text()
    assert "| SnP, clean | SnP, noisy | AGPNet (shipped), clean |" in md and "AGPNet + DAgger under noise, noisy" in md
    dagger = load_dataset(out / "dagger_noise.npz")
    assert dagger.policy == "agpnet>snp" and dataset_noise(dagger) == NOISE
    assert dagger.user_meta["collect"]["label_view"] == "true"
    expert = load_dataset(out / "snp_clean.npz")
    assert expert.policy == "snp" and dataset_noise(expert) == NO_NOISE and expert.episodes() == 3
    run = json.loads((out / "runs" / "agpnet_dagger" / "config.json").read_text())["train"]
    assert run["dataset"] == [str(out / "snp_clean.npz"), str(out / "dagger_noise.npz")] and run["algo"] == "bc"
    assert sorted(dagger.episode_seed.tolist()) == [reproduce.DAGGER_SEED + 1000 * i + k for i in range(3)
                                                    for k in range(2)]  # every paper scenario, as the expert data
    # the noisy cell is the one evaluate gives under the noise
    ev = evaluate(["agpnet"], ["init"], 2, seed=reproduce.SEED_EVAL, backend="light", arch="cpu", noise=NOISE)
    assert data["agpnet@1"]["init"] == ev.table["agpnet"]["init"]
    # a rerun trains and evaluates nothing again
    stamps = {p: p.stat().st_mtime_ns for p in (out / "eval").iterdir()}
    assert main(argv) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "eval").iterdir()} == stamps
    # the DAgger data collected under one noise is refused under another, before anything is written
    with pytest.raises(SystemExit):
        main([*argv[:-6], "--pose-noise", "0.1", "1"])
    assert "collected under pose 0.3 m / 5°" in capsys.readouterr().err
