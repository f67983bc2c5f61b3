"""Mass is exact and results are bit-identical: random sequences of deposits, legs, drops and settles."""

import hashlib
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agpnet_taichi import SoilSim

from .conftest import small_config

CFG = small_config()
WIDTH, HEIGHT = CFG.extent

pose = st.tuples(st.floats(0.05, WIDTH - 0.05), st.floats(0.05, HEIGHT - 0.05), st.floats(-np.pi, np.pi))
ops = st.lists(
    st.one_of(
        st.tuples(st.just("pile"), st.tuples(st.floats(0.0, WIDTH), st.floats(0.0, HEIGHT)),
                  st.floats(0.02, 0.08), st.floats(1e-4, 2e-3)),
        st.tuples(st.just("leg"), pose, st.floats(0.0, 0.3), st.booleans()),
        st.tuples(st.just("drop"), st.tuples(st.floats(0.0, WIDTH), st.floats(0.0, HEIGHT)), st.floats(1e-4, 1e-3)),
        st.tuples(st.just("settle"), st.integers(0, 60)),
    ),
    min_size=1, max_size=6,
)


def run_ops(sim: SoilSim, sequence) -> None:
    """Apply ``sequence``, checking after every step that the quanta equal those put in."""
    expected = sim.total_quanta().copy()
    for op in sequence:
        if op[0] == "pile":
            _, c, sigma, volume = op
            added = sim.deposit_piles([c], np.eye(2) * sigma**2, [volume])
            expected += np.rint(added / CFG.quantum_volume).astype(np.int64)
        elif op[0] == "leg":
            _, (x, y, yaw), length, blade_down = op
            end = np.clip([x + length * np.cos(yaw), y + length * np.sin(yaw)], 0.0, [WIDTH, HEIGHT])
            sim.drive([x, y, yaw], [end[0], end[1], yaw], blade_down=blade_down)
        elif op[0] == "drop":
            _, (x, y), volume = op
            added = sim.drop(x, y, volume, height=0.1)
            expected += np.rint(added / CFG.quantum_volume).astype(np.int64)
        else:
            sim.settle(max_sweeps=op[1])
        assert np.array_equal(sim.total_quanta(), expected), op


@pytest.mark.parametrize("backend", ["taichi", "light"])
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sequence=ops)
def test_quanta_are_exactly_conserved(backend, sequence):
    sim = SoilSim(CFG, num_envs=2, backend=backend, arch="cpu")
    sim.set_heights(np.full(CFG.shape, 0.01))
    run_ops(sim, sequence)


SCRIPT = textwrap.dedent("""
    import hashlib, sys
    import numpy as np
    from agpnet_taichi import SoilSim
    from tests.conftest import small_config
    cfg = small_config()
    sim = SoilSim(cfg, num_envs=3, arch="cpu")
    rng = np.random.default_rng(7)
    sim.set_heights(rng.random((3, *cfg.shape)) * 0.02)
    sim.deposit_piles(rng.random((4, 2)) * 0.6, np.eye(2) * 0.004, rng.random(4) * 2e-3 + 1e-3, envs=[0, 1, 2, 0])
    sim.drop(0.3, 0.3, 1e-3, height=0.2)
    start = np.array([[0.05, 0.3, 0.0], [0.1, 0.1, 0.7], [0.55, 0.5, 3.0]])
    end = start.copy(); end[:, 0] += 0.4 * np.cos(start[:, 2]); end[:, 1] += 0.4 * np.sin(start[:, 2])
    end[:, :2] = np.clip(end[:, :2], 0, 0.6)
    sim.drive(start, end)
    sim.settle(300)
    state = sim.get_state()
    digest = hashlib.sha256(sim.heights().tobytes() + state["particles"].tobytes()).hexdigest()
    from agpnet_taichi.kernels import runtime
    print("DIGEST", digest, runtime.serial)
""")


def _digest(threads: int) -> tuple[str, str]:
    """(digest, whether the kernels' loops ran serially) of SCRIPT run on ``threads`` CPU threads."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, AGPNET_CPU_THREADS=str(threads))
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=root, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return next(tuple(line.split()[1:]) for line in out.stdout.splitlines() if line.startswith("DIGEST"))


def test_bit_identical_across_runs_and_thread_counts():
    """One thread runs the kernels' loops serially (``runtime.serial``), two in the thread pool: the same bits."""
    (one, serial_one), (two, serial_two), (again, _) = _digest(1), _digest(2), _digest(2)
    assert (serial_one, serial_two) == ("True", "False")
    assert one == two == again


def test_same_sequence_same_heights_in_process():
    results = []
    for _ in range(2):
        sim = SoilSim(CFG, num_envs=2, arch="cpu")
        sim.set_heights(np.full(CFG.shape, 0.02))
        sim.deposit_piles([[0.3, 0.3]], np.eye(2) * 0.003, [2e-3])
        sim.drive([0.05, 0.3, 0.0], [0.45, 0.3, 0.0])
        results.append(hashlib.sha256(sim.heights().tobytes()).hexdigest())
    assert results[0] == results[1]


def test_fields_storage_is_bit_identical_to_ndarrays():
    """The two storages run the same kernels on differently held grids: the same sequence, the same bits."""
    digests = []
    for storage in ("ndarray", "fields"):
        sim = SoilSim(CFG, num_envs=2, arch="cpu", storage=storage)
        sim.set_heights(np.full(CFG.shape, 0.01))
        sim.deposit_piles([[0.3, 0.3], [0.2, 0.4]], np.eye(2) * 0.003, [2e-3, 1e-3], envs=[0, 1])
        sim.drop(0.2, 0.2, 5e-4, height=0.1)
        leg = sim.drive([[0.05, 0.3, 0.0], [0.1, 0.1, 0.6]], [[0.45, 0.3, 0.0], [0.4, 0.3, 0.6]])
        sim.settle(200)
        figures = np.concatenate([leg.duration, leg.moved_volume, leg.spilled_volume, sim.volume_above(),
                                  sim.mean_height_above(), sim.max_slope()])
        digests.append(hashlib.sha256(sim.heights().tobytes() + figures.tobytes()).hexdigest())
    assert digests[0] == digests[1]


def test_an_env_does_not_depend_on_its_batch():
    """Env 0 with a short leg gives the same bits alone and beside an env with a long one."""
    start = np.array([[0.05, 0.3, 0.0], [0.05, 0.2, 0.0]])
    end = np.array([[0.25, 0.3, 0.0], [0.55, 0.2, 0.0]])
    results = []
    for b in (1, 2):
        sim = SoilSim(CFG, num_envs=b, arch="cpu")
        sim.set_heights(np.full(CFG.shape, 0.02))
        sim.deposit_piles([[0.3, 0.3]], np.eye(2) * 0.003, [2e-3])
        leg = sim.drive(start[:b], end[:b])
        sim.settle(50)
        results.append((sim.heights()[0], leg.duration[0], leg.moved_volume[0]))
    assert np.array_equal(results[0][0], results[1][0])
    assert results[0][1:] == results[1][1:]
