"""The README's main job: ``agpnet demo`` prints the figures and writes the picture."""

import numpy as np

from agpnet_taichi.cli import main
from agpnet_taichi.config import SimConfig
from agpnet_taichi.demo import run_backend


def test_demo_writes_png_and_prints_table(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert main(["demo", "--out", str(out), "--size", "64", "--piles", "2", "--arch", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert "| taichi | cpu |" in printed and "| light | numpy |" in printed
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind
    assert out.stat().st_mode & 0o044  # readable by others, as a plainly written file would be


def test_demo_grades_and_conserves_mass_in_both_backends():
    cfg = SimConfig.small_dozer(shape=(96, 96))
    for backend in ("taichi", "light"):
        r = run_backend(cfg, backend, "cpu", piles=2, seed=1)
        assert r.mass_error_quanta == 0
        assert r.zone_volume_after < 0.5 * r.zone_volume_before
        assert r.sim_seconds > 0 and np.isfinite(r.moved_volume)
