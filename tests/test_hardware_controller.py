"""SimDozer (the simulator behind the driver interface), the mirrored episode, and closed-loop legs."""

import math

import numpy as np
import pytest

from agpnet_taichi.env import EnvConfig, GradingEnv
from agpnet_taichi.env.six_legs import plan_action
from agpnet_taichi.hardware.controller import (
    Gains,
    LegController,
    LegTimeout,
    Timeouts,
    Tolerances,
)
from agpnet_taichi.hardware.driver import (
    EStopLatched,
    HardwareError,
    Limits,
    OutsideSandbox,
    Sandbox,
)
from agpnet_taichi.hardware.sim_dozer import (
    SimDozer,
    action_legs,
    apply_dumps,
    site_sandbox,
    step_dumps,
)
from agpnet_taichi.sim import SoilSim
from policies import SnPPolicy

from .conftest import small_config


# ---- the key test: a full SnP episode mirrored through the driver interface ---------------------------------
def mirrored_episode(backend: str, scenario: str, seed: int, max_actions: int = 4):
    cfg = EnvConfig(max_actions=max_actions)
    env = GradingEnv(scenario, cfg, backend=backend, arch="cpu")
    obs, _ = env.reset(seed=seed)
    mirror = SoilSim(cfg.sim, backend=backend, arch="cpu")
    mirror.set_state(env.sim.get_state())  # the env's initial heights and target (and particles, none)
    dozer = SimDozer(mirror, pose=env.core.pose[0])
    policy = SnPPolicy(cfg)
    steps = dropped = 0
    with dozer:
        while True:
            action = policy.act(obs[None])[0]
            legs = action_legs(env, action)
            dumps = step_dumps(env)
            for _, start, end, blade_down in legs:
                dozer.run_leg(start, end, blade_down)
            apply_dumps(mirror, dumps)
            dropped += len(dumps)
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            if not info["failed"]:  # the env reports the legs it ran: the same ones
                assert [(n, b) for n, _, _, b in info["legs"]] == [(n, b) for n, _, _, b in legs]
                for (_, s0, e0, _), (_, s1, e1, _) in zip(info["legs"], legs):
                    assert np.array_equal(s0, s1) and np.array_equal(e0, e1)
            assert np.array_equal(dozer.pose(), env.core.pose[0])
            assert np.array_equal(mirror.heights(), env.sim.heights()), f"heights differ after step {steps}"
            if terminated or truncated:
                break
    assert sum(1 for e in dozer.log if e[0] == "leg") == 6 * steps
    assert (dropped > 0) == (scenario != "random")  # Init and Continuous drop loads within 4 actions
    return env, mirror, steps


@pytest.mark.parametrize("scenario", ["init", "continuous", "random"])
def test_mirrored_snp_episode_ends_in_the_envs_height_map_light(scenario):
    env, mirror, steps = mirrored_episode("light", scenario, seed=3)
    assert steps == 4
    assert np.array_equal(mirror.heights(), env.sim.heights())
    assert np.array_equal(mirror.total_quanta(), env.sim.total_quanta())


def test_mirrored_snp_episode_ends_in_the_envs_height_map_taichi_cpu():
    # Continuous: the dumper drops a load within the episode (particles that land and settle), mirrored too.
    env, mirror, _ = mirrored_episode("taichi", "continuous", seed=3)
    assert np.array_equal(mirror.heights(), env.sim.heights())
    assert np.array_equal(mirror.total_quanta(), env.sim.total_quanta())
    state, mine = env.sim.get_state(), mirror.get_state()
    assert state.keys() == mine.keys() and all(np.array_equal(state[k], mine[k]) for k in state)


def test_action_legs_runs_a_failed_action_as_the_step_does():
    cfg = EnvConfig(max_actions=3)
    env = GradingEnv("init", cfg, backend="light")
    env.reset(seed=0)
    n = cfg.observation.pixels
    # Pixel 0 is the view's corner: with the default view it lies outside the site from the start pose.
    legs = action_legs(env, np.array([0, 0]))
    pose = env.core.pose[0].copy()
    _, _, _, _, info = env.step(np.array([0, 0]))
    assert info["failed"]
    assert all(np.array_equal(s[:2], pose[:2]) and np.array_equal(e[:2], pose[:2]) for _, s, e, _ in legs)
    assert np.array_equal(legs[-1][2], env.core.pose[0])
    with pytest.raises(ValueError, match="action"):
        action_legs(env, np.array([0, n]))


# ---- SimDozer's driver side ---------------------------------------------------------------------------------
def prototype_dozer(cls=SimDozer, **kw):
    sim = SoilSim(small_config(), backend="light")
    sim.set_heights(np.zeros(sim.config.shape))
    return cls(sim, pose=(0.3, 0.3, 0.0), **kw)


def test_run_leg_refuses_outside_the_sandbox_or_when_estopped_before_anything_moves():
    cfg = small_config()
    sim = SoilSim(cfg, backend="light")
    sim.deposit_piles([[0.4, 0.3]], np.eye(2) * 0.03**2, [2e-4])
    before = sim.heights()
    dozer = SimDozer(sim, pose=(0.1, 0.3, 0.0), sandbox=Sandbox(0.05, 0.05, 0.45, 0.55))
    with pytest.raises(OutsideSandbox):
        dozer.run_leg((0.1, 0.3, 0.0), (0.5, 0.3, 0.0), True)
    assert np.array_equal(sim.heights(), before) and np.array_equal(dozer.pose(), [0.1, 0.3, 0.0])
    dozer.estop()
    with pytest.raises(EStopLatched):
        dozer.run_leg((0.1, 0.3, 0.0), (0.45, 0.3, 0.0), True)
    assert np.array_equal(sim.heights(), before)
    dozer.reset_estop()
    result = dozer.run_leg((0.1, 0.3, 0.0), (0.45, 0.3, 0.0), True)
    assert result.moved_volume[0] > 0 and not np.array_equal(sim.heights(), before)
    assert np.array_equal(dozer.pose(), [0.45, 0.3, 0.0]) and dozer.time == pytest.approx(result.duration[0])
    dozer.close()
    with pytest.raises(HardwareError, match="closed"):
        dozer.run_leg((0.45, 0.3, 0.0), (0.4, 0.3, 0.0), False)
    assert site_sandbox(sim) == Sandbox(0.0, 0.0, 0.6, 0.6)


def test_run_leg_in_a_batch_drives_only_its_env():
    cfg = small_config()
    sim = SoilSim(cfg, num_envs=3, backend="light")
    sim.deposit_piles([[0.4, 0.3]], np.eye(2) * 0.03**2, [2e-4])
    before = sim.heights()
    SimDozer(sim, env_index=1).run_leg((0.1, 0.3, 0.0), (0.5, 0.3, 0.0), True)
    after = sim.heights()
    assert np.array_equal(after[[0, 2]], before[[0, 2]]) and not np.array_equal(after[1], before[1])
    single = SoilSim(cfg, backend="light")
    single.deposit_piles([[0.4, 0.3]], np.eye(2) * 0.03**2, [2e-4])
    single.drive((0.1, 0.3, 0.0), (0.5, 0.3, 0.0), True)
    assert np.array_equal(single.heights()[0], after[1])


def test_velocity_commands_integrate_a_differential_drive_under_the_limits():
    dozer = prototype_dozer(limits=Limits(max_acceleration=math.inf))
    v = dozer.top_speed
    for _ in range(10):
        applied = dozer.command(0.5, 0.5, 0.0)
    assert applied.clamped == ()
    assert dozer.pose() == pytest.approx([0.3 + 10 * 0.05 * 0.5 * v, 0.3, 0.0])
    assert dozer.time == pytest.approx(0.5)
    for _ in range(10):
        dozer.command(-0.2, 0.2, 0.0)  # in place, counter-clockwise
    x = 0.3 + 0.25 * v
    assert dozer.pose() == pytest.approx([x, 0.3, 10 * 0.05 * 0.4 * v / dozer.track_width])
    dozer.stop()
    assert dozer.velocities == (0.0, 0.0, 0.0)
    limited = prototype_dozer()  # the default acceleration limit clamps from rest
    assert limited.command(1.0, 1.0, 0.0).clamped == ("left", "right")


# ---- closed-loop legs on the kinematic double -------------------------------------------------------------
class BlockedDozer(SimDozer):
    """Stops moving (stuck against something) once ``blocked`` is set; the motors still run."""

    blocked = False

    def _move_to(self, x, y, yaw):
        if not self.blocked:
            super()._move_to(x, y, yaw)


def controller(dozer, **kw):
    return LegController(dozer, dozer.pose, clock=lambda: dozer.time, sleep=lambda s: None, period=0.0, **kw)


TOL = Tolerances(yaw=math.radians(2.0), distance=0.005)


@pytest.mark.parametrize("end", [
    (0.45, 0.3, 0.0),                       # straight ahead
    (0.3, 0.3, math.radians(120)),          # turn in place
    (0.15, 0.3, 0.0),                       # reverse, facing forward
    (0.4, 0.45, math.atan2(0.15, 0.1)),     # turn to face, then drive
    (0.2, 0.2, -2.5),                       # a general leg: turn, drive, turn to the end yaw
])
def test_controller_reaches_the_end_of_a_leg_within_tolerance(end):
    dozer = prototype_dozer()
    report = controller(dozer, tolerances=TOL).run_leg(dozer.pose(), end, blade_down=False)
    pose = dozer.pose()
    assert report.position_error < 2 * TOL.distance, pose
    assert abs(report.yaw_error) < TOL.yaw
    assert np.allclose(report.pose, pose) and report.commands > 0
    assert dozer.velocities == (0.0, 0.0, 0.0)  # stopped at the end of the leg
    cmds = [e for e in dozer.log if e[0] == "command"]
    assert cmds and cmds[-1][3] == Gains().blade_up  # the blade held up (ramped under its limit)


def test_controller_runs_an_actions_six_legs():
    dozer = prototype_dozer()
    legs = plan_action(dozer.pose()[None], np.array([[0.45, 0.4]]), np.array([[0.2, 0.25]]), np.array([0.0]))
    ctl = controller(dozer, tolerances=TOL)
    reports, last_blade = [], []
    for leg in legs:
        reports.append(ctl.run_leg(leg.start[0], leg.end[0], leg.blade_down))
        last_blade.append(dozer.log[-1][3] if dozer.log else None)
    assert len(reports) == 6
    assert all(r.position_error < 3 * TOL.distance and abs(r.yaw_error) < TOL.yaw for r in reports)
    # The push leg holds the blade down, the others up (the blade channel's last command of each leg).
    g = Gains()
    assert last_blade[1] == g.blade_down and [last_blade[k] for k in (0, 2, 4)] == [g.blade_up] * 3
    assert dozer.pose()[:2] == pytest.approx([0.2, 0.25], abs=3 * TOL.distance)


def test_a_blocked_leg_times_out_and_stops_the_motors():
    dozer = prototype_dozer(BlockedDozer)
    dozer.blocked = True
    ctl = controller(dozer, tolerances=TOL, timeouts=Timeouts(rotate=2.0, drive=3.0))
    with pytest.raises(LegTimeout, match="drive to the end"):
        ctl.run_leg(dozer.pose(), (0.5, 0.3, 0.0), blade_down=True)
    assert dozer.velocities == (0.0, 0.0, 0.0)
    assert dozer.time == pytest.approx(3.0, abs=0.2)  # closed on the pose, bounded by the clock
    with pytest.raises(LegTimeout, match="rotate"):
        ctl.run_leg(dozer.pose(), (0.3, 0.3, 1.0), blade_down=False)
    assert dozer.velocities == (0.0, 0.0, 0.0)
    assert issubclass(LegTimeout, HardwareError)


def test_a_target_outside_the_sandbox_is_refused_before_any_motion():
    dozer = prototype_dozer(sandbox=Sandbox(0.1, 0.1, 0.5, 0.5))
    with pytest.raises(OutsideSandbox):
        controller(dozer).run_leg(dozer.pose(), (0.55, 0.3, 0.0), blade_down=True)
    assert dozer.log == [] and np.array_equal(dozer.pose(), [0.3, 0.3, 0.0])


def test_an_error_mid_leg_stops_the_motors():
    dozer = prototype_dozer()
    polls = []

    def pose_source():
        polls.append(1)
        if len(polls) == 20:
            dozer.estop()
        return dozer.pose()

    with pytest.raises(EStopLatched):
        LegController(dozer, pose_source, clock=lambda: dozer.time, period=0.0).run_leg(
            dozer.pose(), (0.5, 0.3, 0.0), blade_down=True)
    assert dozer.velocities == (0.0, 0.0, 0.0) and dozer.estopped
    with pytest.raises(ValueError, match="gains.max_speed"):
        Gains(max_speed=1.5)


# ---- replay ------------------------------------------------------------------------------------------------
def test_replay_plays_a_recorded_log_back_into_a_fresh_sim_dozer(tmp_path):
    from agpnet_taichi.hardware.replay import ReplayDozer

    def fresh():
        sim = SoilSim(small_config(), backend="light")
        sim.deposit_piles([[0.35, 0.3]], np.eye(2) * 0.03**2, [2e-4])
        return SimDozer(sim, pose=(0.1, 0.3, 0.0))

    first = fresh()
    first.run_leg((0.1, 0.3, 0.0), (0.45, 0.3, 0.0), True)
    for _ in range(5):
        first.command(0.3, -0.3, 0.5)
    first.run_leg((0.45, 0.3, 0.0), (0.45, 0.3, 1.0), False)
    path = ReplayDozer(first.log).save(tmp_path / "run.json")
    second = fresh()
    ReplayDozer.load(path).play(second)
    assert np.array_equal(second.sim.heights(), first.sim.heights())
    assert len(second.log) == len(first.log)
    assert np.array_equal(second.pose(), first.pose()) and second.velocities == (0.0, 0.0, 0.0)
    path.write_text(path.read_text()[:40])  # cut short
    with pytest.raises(ValueError, match="cut short"):
        ReplayDozer.load(path)
    with pytest.raises(ValueError, match="replay entry"):
        ReplayDozer([("command", 2.0, 0.0, 0.0)])
