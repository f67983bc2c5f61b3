"""Episode figures: each writes one valid file atomically, the GIF has a frame per map, and bad input is refused
before anything is written. Synthetic episodes on a tiny site, drawn at a low dpi."""

import numpy as np
import pytest
from PIL import Image

from agpnet_taichi.sim.config import SimConfig
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.experiments.figures import (LEGS_PER_ACTION, episode_animation, snapshot_figure, stage_ranges,
                                   trajectory_figure, write_episode_figures)
from agpnet_taichi.sim.observation import ObservationConfig
from agpnet_taichi.env.episode import Episode
from agpnet_taichi.env.scenarios import ScenarioConfig

PNG = b"\x89PNG\r\n\x1a\n"
DPI = 30


@pytest.fixture(scope="module")
def config():
    """The 1:9 prototype on a 0.96 m x 0.64 m site of 2 cm cells (32 x 48)."""
    return EnvConfig(sim=SimConfig.prototype(shape=(32, 48), cell_size=0.02), scenario=ScenarioConfig.prototype(),
                     observation=ObservationConfig(view=(16, 16), downsample_log2=2))


def make_episode(config, actions=4, maps=True, failed_last=False):
    """An episode of ``actions`` pushes along +x over a pile that shrinks as it is graded."""
    rows, cols = config.sim.shape
    dx = config.sim.cell_size
    y, x = (np.mgrid[0:rows, 0:cols] + 0.5) * dx
    poses = np.column_stack([0.1 + 0.1 * np.arange(actions + 1), np.full(actions + 1, 0.32),
                             np.zeros(actions + 1)])
    run = actions - 1 if failed_last else actions
    traj = [poses[0]]
    for t in range(run):  # six legs per action: face p, push, reverse, face s, drive to s, face piles
        p = poses[t] + [0.3, 0.05 * (-1) ** t, 0.0]
        traj += [poses[t], p, poses[t], poses[t], poses[t + 1], poses[t + 1]]
    dh = np.stack([(1 - t / (actions + 1)) * 0.05 * np.exp(-((x - 0.5) ** 2 + (y - 0.32) ** 2) / 0.01) - 0.01
                   for t in range(actions + 1)]).astype(np.float32)
    return Episode(policy="synthetic", scenario="init", seed=0,
                   observations=np.zeros((actions, 2, 4, 4), np.float32),
                   actions=np.zeros((actions, 2), np.int64), rewards=np.full(actions, 0.25), poses=poses,
                   trajectory=np.array(traj), volume=0.001, height=0.002, time=12.0 * actions,
                   total_reward=0.25 * actions, done=not failed_last, failed=failed_last, truncated=False,
                   volume_first=0.004, height_first=0.005, maps=dh if maps else None,
                   target_zone=x < 0.7)


def assert_only(directory, *names):
    """Exactly these files, so no temporary file was left behind."""
    assert sorted(p.name for p in directory.iterdir()) == sorted(names)


def test_trajectory_and_snapshot_figures_are_pngs(config, tmp_path):
    ep = make_episode(config)
    assert len(ep.trajectory) == 1 + LEGS_PER_ACTION * ep.length
    out = trajectory_figure(ep, config, tmp_path / "traj.png", stages=3, dpi=DPI)
    assert out == tmp_path / "traj.png" and out.read_bytes()[:8] == PNG
    out = snapshot_figure(ep, config, tmp_path / "snap.png", dpi=DPI)
    assert out.read_bytes()[:8] == PNG
    assert_only(tmp_path, "traj.png", "snap.png")
    assert Image.open(tmp_path / "traj.png").size[0] > Image.open(tmp_path / "snap.png").size[0]  # three panels


def test_other_figure_formats_and_odd_episodes(config, tmp_path):
    """A PDF by its suffix; more stages than actions, no actions at all, a failed last action, no target zone."""
    trajectory_figure(make_episode(config), config, tmp_path / "traj.pdf", dpi=DPI)
    assert (tmp_path / "traj.pdf").read_bytes()[:5] == b"%PDF-"
    trajectory_figure(make_episode(config, actions=2), config, tmp_path / "two.png", stages=5, dpi=DPI)
    empty = make_episode(config, actions=0)
    trajectory_figure(empty, config, tmp_path / "none.png", dpi=DPI)
    snapshot_figure(empty, config, tmp_path / "none_snap.png", dpi=DPI)
    failed = make_episode(config, failed_last=True)
    failed.target_zone = None
    trajectory_figure(failed, config.sim, tmp_path / "failed.png", dpi=DPI)  # a bare SimConfig is enough
    for name in ("two.png", "none.png", "none_snap.png", "failed.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG
    assert_only(tmp_path, "traj.pdf", "two.png", "none.png", "none_snap.png", "failed.png")


def test_stage_ranges_split_the_actions_consecutively():
    assert stage_ranges(10, 3) == [(0, 4), (4, 7), (7, 10)]
    assert stage_ranges(2, 3) == [(0, 1), (1, 2)]
    assert stage_ranges(0, 3) == [(0, 0)]
    assert stage_ranges(5, 1) == [(0, 5)]


def test_animation_gif_has_one_frame_per_map(config, tmp_path):
    ep = make_episode(config)
    out = episode_animation(ep, config, tmp_path / "ep.gif", fps=5, dpi=DPI)
    assert out.read_bytes()[:6] == b"GIF89a"
    with Image.open(out) as gif:
        assert gif.n_frames == ep.length + 1
        assert gif.info["duration"] == 200
    episode_animation(make_episode(config, actions=0), config, tmp_path / "one.gif", dpi=DPI)
    with Image.open(tmp_path / "one.gif") as gif:
        assert gif.n_frames == 1
    assert_only(tmp_path, "ep.gif", "one.gif")


def test_animation_mp4(config, tmp_path):
    import cv2

    ep = make_episode(config, actions=3)
    out = episode_animation(ep, config, tmp_path / "ep.mp4", dpi=DPI)
    video = cv2.VideoCapture(str(out))
    frames = 0
    while video.read()[0]:
        frames += 1
    video.release()
    assert frames == ep.length + 1
    assert_only(tmp_path, "ep.mp4")


def test_write_episode_figures(config, tmp_path):
    out_dir = tmp_path / "figs" / "nested"
    paths = write_episode_figures(make_episode(config), config, out_dir, "snp_init_0", dpi=DPI)
    assert paths == [out_dir / "snp_init_0_trajectory.png", out_dir / "snp_init_0_snapshots.png",
                     out_dir / "snp_init_0.gif"]
    assert paths[0].read_bytes()[:8] == PNG and paths[1].read_bytes()[:8] == PNG
    assert paths[2].read_bytes()[:6] == b"GIF89a"
    assert_only(out_dir, *(p.name for p in paths))


def test_missing_maps_are_refused_everywhere(config, tmp_path):
    ep = make_episode(config, maps=False)
    calls = [lambda: trajectory_figure(ep, config, tmp_path / "a.png"),
             lambda: snapshot_figure(ep, config, tmp_path / "b.png"),
             lambda: episode_animation(ep, config, tmp_path / "c.gif"),
             lambda: write_episode_figures(ep, config, tmp_path / "out", "x")]
    for call in calls:
        with pytest.raises(ValueError, match=r"record_maps"):
            call()
    assert_only(tmp_path)  # nothing written, not even the output folder


@pytest.mark.parametrize("call, match", [
    (lambda ep, c, d: trajectory_figure(ep, c, d / "a.png", stages=0), r"stages must be an integer >= 1"),
    (lambda ep, c, d: trajectory_figure(ep, c, d / "a.png", stages=1.5), r"stages"),
    (lambda ep, c, d: trajectory_figure(ep, c, d / "a.png", stages=True), r"stages"),
    (lambda ep, c, d: trajectory_figure(ep, c, d / "a.jpeg"), r"\.png, \.pdf, \.svg"),
    (lambda ep, c, d: snapshot_figure(ep, c, d / "a.png", dpi=0), r"dpi must be a number in \(0, 1000\]"),
    (lambda ep, c, d: episode_animation(ep, c, d / "a.gif", fps=0), r"fps must be a number in \(0, 100\]"),
    (lambda ep, c, d: episode_animation(ep, c, d / "a.gif", fps=-1), r"fps"),
    (lambda ep, c, d: episode_animation(ep, c, d / "a.gif", fps=float("nan")), r"fps"),
    (lambda ep, c, d: episode_animation(ep, c, d / "a.avi"), r"\.gif, \.mp4"),
    (lambda ep, c, d: write_episode_figures(ep, c, d / "out", "x", fps=0), r"fps"),
    (lambda ep, c, d: write_episode_figures(ep, c, d / "out", "x", stages=0), r"stages"),
    (lambda ep, c, d: write_episode_figures(ep, c, d / "out", "a/b"), r"prefix"),
    (lambda ep, c, d: write_episode_figures(ep, c, d / "out", ""), r"prefix"),
    (lambda ep, c, d: trajectory_figure(ep, "config", d / "a.png"), r"config must be an EnvConfig"),
])
def test_bad_input_is_refused(config, tmp_path, call, match):
    with pytest.raises(ValueError, match=match):
        call(make_episode(config), config, tmp_path)
    assert_only(tmp_path)


def test_inconsistent_episode_is_refused(config, tmp_path):
    ep = make_episode(config)
    ep.maps = ep.maps[:, :, :-1]
    with pytest.raises(ValueError, match=r"episode.maps must have shape \(T \+ 1, H, W\) = \(5, 32, 48\)"):
        snapshot_figure(ep, config, tmp_path / "a.png")
    ep = make_episode(config)
    ep.poses = ep.poses[:-1]
    with pytest.raises(ValueError, match=r"episode.poses"):
        episode_animation(ep, config, tmp_path / "a.gif")
    ep = make_episode(config)
    ep.target_zone = ep.target_zone[:-1]
    with pytest.raises(ValueError, match=r"episode.target_zone"):
        trajectory_figure(ep, config, tmp_path / "a.png")
    assert_only(tmp_path)
