"""``hardware.mirror.run_episode``: an episode on a driver, recorded, compared; and perception end to end."""

import math

import numpy as np
import pytest
from agpnet_taichi.policies import make_policy

from agpnet_taichi import SimConfig
from agpnet_taichi.env import EnvConfig, GradingEnv
from agpnet_taichi.hardware.compare import compare_session
from agpnet_taichi.hardware.controller import LegController, Tolerances
from agpnet_taichi.hardware.mirror import run_episode
from agpnet_taichi.hardware.session import SessionRecorder, load_session
from agpnet_taichi.hardware.sim_dozer import SimDozer
from agpnet_taichi.sim.observation import ObservationConfig
from agpnet_taichi.env.scenarios import ScenarioConfig
from agpnet_taichi.sim import SoilSim


def tiny_config(steps: int) -> EnvConfig:
    """The 1:9 prototype on a 0.96 m x 0.64 m site of 2 cm cells (32 x 48), as in test_hardware_session."""
    return EnvConfig(sim=SimConfig.prototype(shape=(32, 48), cell_size=0.02), scenario=ScenarioConfig.prototype(),
                     observation=ObservationConfig(view=(16, 16), downsample_log2=2), max_actions=steps)


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        self.t += 0.25
        return self.t


def test_recorded_sim_episode_compares_exactly(tmp_path):
    steps = 3  # Init's dumper drops its first row in step 4: none within these steps (compare skips it)
    cfg = tiny_config(steps)
    env = GradingEnv("init", cfg, backend="light", arch="cpu")
    dozer = SimDozer(SoilSim(cfg.sim, backend="light"))
    env.reset(seed=5)
    rec = SessionRecorder(tmp_path / "run.npz", cfg, target=env.sim.target()[0], user={"source": "mirror test"})
    with dozer:
        summary = run_episode(env, make_policy("snp", cfg, 0), dozer, recorder=rec, seed=5, clock=FakeClock())
    assert summary.steps == steps and summary.truncated and summary.done and summary.reports == ()
    assert np.array_equal(summary.pose, env.core.pose[0])
    assert np.array_equal(dozer.sim.heights(), env.sim.heights())  # the mirror is the env, exactly
    session = load_session(summary.session)
    assert session.steps == steps and len(session.leg_step) == 6 * steps and len(session.commands) == 0
    assert list(session.map_after) == list(range(steps + 1)) == list(session.pose_after)
    assert np.all(np.diff(session.action_time) > 0) and session.map_time[0] < session.action_time[0]
    assert not np.array_equal(session.maps[0], session.maps[-1])  # the soil did move
    result = compare_session(summary.session, backends="light")
    light = result.backends["light"]
    assert light.steps == list(range(1, steps + 1))
    print("rmse per step:", [m["rmse"] for m in light.metrics])
    for m in light.metrics:
        assert m["rmse"] == m["mae"] == m["bias"] == m["chamfer"] == 0.0 and m["iou"] == 1.0


def test_dumps_are_mirrored_but_not_compared(tmp_path):
    """Five Init actions: the dumper drops its first row in the fourth step, after its legs. The mirror has it
    (equal to the env); compare does not replay the dumper, so the maps differ from step 4 on, not before."""
    cfg = tiny_config(5)
    env = GradingEnv("init", cfg, backend="light", arch="cpu")
    dozer = SimDozer(SoilSim(cfg.sim, backend="light"))
    env.reset(seed=5)
    rec = SessionRecorder(tmp_path / "run.npz", cfg, target=env.sim.target()[0])
    summary = run_episode(env, make_policy("snp", cfg, 0), dozer, recorder=rec, seed=5, clock=FakeClock())
    assert summary.steps == 5 and np.array_equal(dozer.sim.heights(), env.sim.heights())
    rmse = [m["rmse"] for m in compare_session(summary.session, backends="light").backends["light"].metrics]
    print("rmse per step, a dump in step 4:", rmse)
    assert rmse[:3] == [0.0] * 3 and min(rmse[3:]) > 0.001


def test_closed_loop_episode_on_velocity_commands(tmp_path):
    cfg = tiny_config(1)
    env = GradingEnv("init", cfg, backend="light", arch="cpu")
    sim = SoilSim(cfg.sim, backend="light")
    dozer = SimDozer(sim)
    tol = Tolerances(yaw=math.radians(2.0), distance=0.005)
    ctl = LegController(dozer, dozer.pose, tolerances=tol, clock=lambda: dozer.time, sleep=lambda s: None,
                        period=0.0)
    before = sim.heights().copy()
    rec = SessionRecorder(tmp_path / "loop.npz", cfg)
    summary = run_episode(env, make_policy("snp", cfg, 0), dozer, controller=ctl, recorder=rec, seed=5,
                          clock=lambda: dozer.time)
    assert summary.steps == 1 and len(summary.reports) == 6 and ctl.driver is dozer
    errors = [(r.position_error, abs(r.yaw_error)) for r in summary.reports]
    print("closed-loop leg errors (m, rad):", errors)
    assert all(p < 3 * tol.distance and y < tol.yaw for p, y in errors)
    assert np.hypot(*(summary.pose[:2] - env.core.pose[0, :2])) < 3 * tol.distance  # where the env's legs end
    assert dozer.velocities == (0.0, 0.0, 0.0)
    # Velocity commands move the pose, never soil: the SimDozer's soil is as it was (the env's moved).
    assert np.array_equal(sim.heights(), before)
    session = load_session(summary.session)
    assert len(session.leg_step) == 6 and len(session.commands) == sum(r.commands for r in summary.reports) > 0
    assert np.abs(session.commands).max() <= 1


def test_a_failing_leg_stops_the_driver_and_keeps_the_session(tmp_path):
    cfg = tiny_config(3)
    env = GradingEnv("init", cfg, backend="light", arch="cpu")
    dozer = SimDozer(SoilSim(cfg.sim, backend="light"))
    calls = []
    real = dozer.run_leg

    def run_leg(*a):
        calls.append(1)
        if len(calls) == 8:  # the second action's second leg
            dozer.command(0.1, 0.1, 0.0)
            raise RuntimeError("link lost")
        return real(*a)

    dozer.run_leg = run_leg
    rec = SessionRecorder(tmp_path / "cut.npz", cfg)
    with pytest.raises(RuntimeError, match="link lost"):
        run_episode(env, make_policy("snp", cfg, 0), dozer, recorder=rec, seed=5, clock=FakeClock())
    assert dozer.velocities == (0.0, 0.0, 0.0)
    assert load_session(tmp_path / "cut.npz").steps == 1  # saved up to the last whole step
    other = object()  # hardware: legs need a controller, a recorder needs measure()
    with pytest.raises(ValueError, match="needs a controller"):
        run_episode(env, None, other, recorder=rec)
    with pytest.raises(ValueError, match="measure"):
        run_episode(env, None, other, controller=LegController(other, lambda: np.zeros(3)), recorder=rec)


# ---- perception end to end: calibrate's pose into project_depth, on a depth frame ray-cast from a mesh --------
def cast_depth(mesh, pose, intrinsics, size, chunk=8192):
    """The depth (mm along the optical axis, 0 where no triangle is hit) of every pixel of a pinhole camera at
    ``pose`` looking at ``mesh``: the exact ray/triangle intersection per pixel, as a z-buffered rasterizer in
    numpy (trimesh's ``mesh.ray`` needs rtree or embree, which trimesh does not install). A pixel's ray hits a
    triangle in front of the camera iff the pixel centre lies in the triangle's projection; the hit's depth
    is the ray's intersection with the triangle's plane. Back faces (the bottom, the walls seen from inside)
    are culled."""
    w, h = size
    tri = mesh.triangles
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    tri = tri[np.einsum("ij,ij->i", pose.position - tri[:, 0], normal) > 0]  # faces towards the camera
    cam = pose.to_camera(tri)  # (T, 3, 3)
    assert np.all(cam[..., 2] > 0)
    uv = np.stack([intrinsics.fx * cam[..., 0] / cam[..., 2] + intrinsics.cx,
                   intrinsics.fy * cam[..., 1] / cam[..., 2] + intrinsics.cy], axis=-1)  # (T, 3, 2)
    n = np.cross(cam[:, 1] - cam[:, 0], cam[:, 2] - cam[:, 0])
    c = np.einsum("ij,ij->i", n, cam[:, 0])
    lo = np.ceil(uv.min(axis=1)).astype(np.int64)
    span = int((np.floor(uv.max(axis=1)).astype(np.int64) - lo).max()) + 1
    du, dv = np.meshgrid(np.arange(span), np.arange(span))
    du, dv = du.ravel(), dv.ravel()
    depth = np.full(w * h, np.inf)
    for k in range(0, len(tri), chunk):
        s = slice(k, k + chunk)
        u = lo[s, 0, None] + du  # (t, span^2) candidate pixels
        v = lo[s, 1, None] + dv
        p = uv[s]
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        sign = None
        for a, b in ((0, 1), (1, 2), (2, 0)):  # edge functions: the same sign (or 0) for all three edges
            e = ((p[:, b, 0] - p[:, a, 0])[:, None] * (v - p[:, a, 1, None])
                 - (p[:, b, 1] - p[:, a, 1])[:, None] * (u - p[:, a, 0, None]))
            sign = np.sign(e) if sign is None else sign
            inside &= (e * sign >= -1e-9) | (sign == 0)
        ti, ci = np.nonzero(inside)
        uu, vv = u[ti, ci], v[ti, ci]
        d = np.stack([(uu - intrinsics.cx) / intrinsics.fx, (vv - intrinsics.cy) / intrinsics.fy,
                      np.ones(len(uu))], axis=1)
        z = c[s][ti] / np.einsum("ij,ij->i", n[s][ti], d)  # the ray s d meets the plane n . p = c at s = z
        np.minimum.at(depth, vv * w + uu, z)
    depth = depth.reshape(h, w)
    return np.where(np.isfinite(depth), depth * 1000.0, 0.0)


def test_calibrated_pose_projects_a_ray_cast_terrain():
    from agpnet_taichi.hardware.aruco import calibrate
    from agpnet_taichi.hardware.depth import project_depth
    from agpnet_taichi.hardware.mesh import height_map_to_mesh, mesh_to_height_map

    from .test_hardware_aruco import INTRINSICS, LAYOUT, POSES, SIZE, _pose, _render

    eye, target, up, _ = POSES[0]
    truth = _pose(eye, target, up)
    pose = calibrate(_render(truth, None, seed=7), INTRINSICS, LAYOUT)  # the colour camera = the depth camera
    config = SimConfig.prototype()  # 100 x 150 cells of 1 cm: the 1.5 m x 1.0 m sandbox the markers frame
    rows, cols = config.shape
    y, x = (np.mgrid[0:rows, 0:cols] + 0.5) * config.cell_size
    terrain = (0.06 * np.exp(-((x - 0.5) ** 2 + (y - 0.45) ** 2) / (2 * 0.12**2))
               + 0.03 * np.exp(-((x - 1.1) ** 2 + (y - 0.6) ** 2) / (2 * 0.08**2)) + 0.002 * x)
    mesh = height_map_to_mesh(terrain, config.cell_size)
    assert np.allclose(mesh_to_height_map(mesh, config.shape, config.cell_size), terrain)
    depth = cast_depth(mesh, truth, INTRINSICS, SIZE)
    rng = np.random.default_rng(0)
    frame = np.rint(depth + rng.normal(0.0, 1.0, depth.shape) * (depth > 0)).astype(np.uint16)  # 1 mm noise
    frame[rng.random(frame.shape) < 0.03] = 0  # 3 % dropouts
    frame[400:440, 500:540] = 0  # a shadow
    out = {}
    for name, p in (("calibrated", pose), ("true", truth)):
        maps = project_depth(frame, INTRINSICS, config, camera_pose=p)
        err = maps.heights - terrain
        out[name] = (float(np.sqrt(np.mean(err**2))), float(err.sum() / terrain.sum()), maps.coverage)
    print("height RMSE (m), relative volume error, coverage:", out,
          f"calibration position error {np.linalg.norm(pose.position - truth.position) * 1e3:.2f} mm")
    rmse, volume, coverage = out["calibrated"]
    assert 0.99 < coverage < 1.0  # the shadow's cells were filled from their neighbours
    assert rmse < 0.001 and abs(volume) < 0.01  # measured: 0.21 mm, -0.35 % (true pose: 0.20 mm, -0.03 %)
    assert out["true"][0] < 0.001
