"""The README's main job: ``agpnet demo`` grades Init sites with SnP, the shipped policy and the random one,
prints the metrics table and writes the figures; ``agpnet pushes``, the soil core's demo, prints its table and writes a PNG."""

import numpy as np
import pytest

from agpnet_taichi.cli import main
from agpnet_taichi.experiments.demo import run_backend
from agpnet_taichi.sim.config import SimConfig

PNG, GIF = b"\x89PNG\r\n\x1a\n", (b"GIF87a", b"GIF89a")
FIGURES = ("snp_init_ep0_trajectory.png", "snp_init_ep0_snapshots.png", "snp_init_ep0.gif")


def _check_demo(tmp_path, printed: str, backend: str, episodes: int) -> None:
    out = tmp_path / "figs"
    rows = [line for line in printed.splitlines() if line.startswith("| ")]
    assert [row.split(" | ")[:2] for row in rows[1:]] == [["| snp", "init"], ["| agpnet", "init"],
                                                          ["| random", "init"]]
    assert f"{episodes} episodes per cell, seeds 0 .. {episodes - 1}, {backend} backend" in printed
    assert sorted(p.name for p in out.iterdir()) == sorted(FIGURES)  # no temporary file left behind
    assert list(tmp_path.iterdir()) == [out]
    for name in FIGURES:
        assert f"figure: {out / name}" in printed
        head = (out / name).read_bytes()[:8]
        assert head == PNG if name.endswith(".png") else head[:6] in GIF


def test_demo_grades_init_prints_table_and_writes_figures(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["demo", "--out", str(out), "--backend", "light", "--episodes", "1", "--max-actions", "3"]) == 0
    _check_demo(tmp_path, capsys.readouterr().out, "light", 1)


def test_demo_on_taichi(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["demo", "--out", str(out), "--arch", "cpu", "--episodes", "2", "--max-actions", "2"]) == 0
    _check_demo(tmp_path, capsys.readouterr().out, "taichi", 2)


def test_demo_refuses_a_file_as_out(tmp_path, capsys):
    out = tmp_path / "figs"
    out.write_text("")
    with pytest.raises(SystemExit):
        main(["demo", "--out", str(out), "--backend", "light"])
    assert "--out must be a folder" in capsys.readouterr().err


def test_pushes_writes_png_and_prints_table(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert main(["pushes", "--out", str(out), "--size", "64", "--piles", "2", "--arch", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert "| taichi | cpu |" in printed and "| light | numpy |" in printed
    assert out.read_bytes()[:8] == PNG
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind
    assert out.stat().st_mode & 0o044  # readable by others, as a plainly written file would be


def test_pushes_grade_and_conserve_mass_in_both_backends():
    cfg = SimConfig.small_dozer(shape=(96, 96))
    for backend in ("taichi", "light"):
        r = run_backend(cfg, backend, "cpu", piles=2, seed=1)
        assert r.mass_error_quanta == 0
        assert r.zone_volume_after < 0.5 * r.zone_volume_before
        assert r.sim_seconds > 0 and np.isfinite(r.moved_volume)


def test_train_flags_are_the_train_config_fields(monkeypatch):
    """``agpnet train``'s flags come from ``TrainConfig``'s declaration: every field but the noise (its own two
    flags) has one, with the field's default, and a parsed command line rebuilds the config field for field."""
    import dataclasses

    from agpnet_taichi.cli import train as train_command
    from agpnet_taichi.policies.train import TrainConfig

    seen = {}
    monkeypatch.setattr(train_command, "run", lambda args: seen.setdefault("args", args) and 0)
    main(["train", "--algo", "rl", "--total-steps", "512", "--out", "runs/x", "--no-outside-mask", "--cl-pad", "1",
          "--lambda-sigma", "2.5", "--dataset", "a.npz", "b.npz"])
    args = seen["args"]
    for f in dataclasses.fields(TrainConfig):
        if f.name == "noise":
            continue
        assert hasattr(args, f.name), f.name
        given = {"algo": "rl", "total_steps": 512, "out": "runs/x", "outside_mask": False, "cl_pad": 1,
                 "lambda_sigma": 2.5, "dataset": ["a.npz", "b.npz"]}
        assert getattr(args, f.name) == given.get(f.name, f.default), f.name
