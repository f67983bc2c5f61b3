"""The physical validation suite (``agpnet_taichi.experiments.physics_suite``): its measuring function and its
report."""

import json
import math

import numpy as np
import pytest

from agpnet_taichi.experiments.physics_suite import (
    cone_slopes,
    flank_slope,
    physics_markdown,
    physics_report,
    slope_tolerance,
)

from .conftest import SHARED, small_config

KEYS = {"name", "backend", "reference", "measured", "error", "unit", "tolerance", "pass", "note"}


@pytest.mark.parametrize("slope_deg", [25.0, 32.0, 40.0])
def test_flank_slope_of_a_perfect_cone_is_its_slope(slope_deg):
    """A cone built by hand as heights (no simulation): axis and diagonal flanks measure its slope."""
    n, dx, c = 61, 0.02, 30
    ys, xs = np.mgrid[:n, :n]
    r = np.hypot(ys - c, xs - c) * dx
    h = np.clip(0.4 - math.tan(math.radians(slope_deg)) * r, 0, None)
    s = cone_slopes(h, dx)
    assert s["apex"] == [c, c]
    for d in ("axis", "diagonal"):
        assert s[d]["mean"] == pytest.approx(slope_deg, abs=1e-9)
        assert s[d]["max"] - s[d]["min"] < 1e-9
        assert s[d]["points"] >= 8
    # one flank on its own, and the too-short case
    assert flank_slope(h, (c, c), (0, 1), dx)[0] == pytest.approx(slope_deg, abs=1e-9)
    assert math.isnan(flank_slope(np.zeros((5, 5)), (2, 2), (0, 1), dx)[0])


def test_slope_tolerance_shrinks_with_the_fitted_run():
    assert slope_tolerance(32.0, 5) > slope_tolerance(32.0, 20) > 0
    assert slope_tolerance(32.0, 1000) < 0.05


@pytest.fixture(scope="module")
def reports():
    cfg = small_config()
    first = physics_report(arch="cpu", shared=SHARED, config=cfg)
    second = physics_report(arch="cpu", shared=SHARED, config=cfg)
    return first, second


def test_report_is_deterministic_and_json(reports):
    first, second = reports
    assert json.dumps(first, sort_keys=True) == json.dumps(second, sort_keys=True)
    assert json.loads(json.dumps(first)) == first


def test_every_check_is_well_formed(reports):
    report = reports[0]
    assert report["backends"] == ["taichi", "light"]
    assert len(report["checks"]) >= 10
    for ch in report["checks"]:
        assert set(ch) == KEYS
        assert ch["backend"] in ("taichi", "light")
        if ch["pass"] is not None:
            for key in ("reference", "measured", "error", "tolerance"):
                assert ch[key] is not None and math.isfinite(ch[key]), (ch["name"], key)
            assert ch["error"] == pytest.approx(ch["measured"] - ch["reference"])
            assert ch["pass"] == (abs(ch["error"]) <= ch["tolerance"])
    # the light backend models no slippage: its slope checks are n/a, not failures
    light = [ch for ch in report["checks"] if ch["backend"] == "light"]
    assert light and all(ch["pass"] is None for ch in light)
    md = physics_markdown(report)
    assert md.count("\n| ") == len(report["checks"]) + 2  # header, rule and one row per check


def test_taichi_repose_and_pile_checks_pass_on_a_small_config(reports):
    checks = {(ch["name"], ch["backend"]): ch for ch in reports[0]["checks"]}
    for d in ("axis", "diagonal"):
        ch = checks[(f"repose angle of a settled column ({d})", "taichi")]
        assert ch["pass"] is True, ch
        assert abs(ch["error"]) < 1.0  # in fact much closer than its tolerance
        assert checks[(f"dumped pile flank slope ({d})", "taichi")]["pass"] is True
    assert checks[("blade load at capacity / SAE J1265", "taichi")]["pass"] is True


def test_sandbox_check_is_skipped_without_shared():
    report = physics_report(arch="cpu", shared=None, backends=("light",), config=small_config())
    sandbox = [ch for ch in report["checks"] if ch["name"].startswith("real sandbox")]
    assert len(sandbox) == 1 and sandbox[0]["pass"] is None and sandbox[0]["note"].startswith("skipped")


@pytest.mark.skipif(not (SHARED / "data/real_sandbox/kinect_v2_depth_pile.npy").is_file(),
                    reason="the real sandbox frames are not in ../shared")
def test_real_sandbox_pile_is_nearly_stable(reports):
    ch = next(c for c in reports[0]["checks"] if c["name"].startswith("real sandbox") and c["backend"] == "taichi")
    assert 0 < ch["measured"] < 0.05


def test_sensitivity_sweep_runs_and_varies_only_its_parameter():
    from agpnet_taichi.experiments.physics_suite import sensitivity_markdown, sensitivity_sweep

    sweep = sensitivity_sweep(episodes=1, arch="cpu", sweep={"blade_capacity": (1.25,)})
    (row,) = sweep["rows"]
    assert row["parameter"] == "blade_capacity" and row["repose_angle_deg"] == 32.0
    assert row["j1265_capacity"] == pytest.approx(1.25 * 0.8 * 2.44 * 0.84**2)
    assert all(math.isfinite(row[k]) for k in ("volume", "height", "time", "reward"))
    assert sensitivity_markdown(sweep).count("\n| ") == 3
    with pytest.raises(ValueError, match="parameter"):
        sensitivity_sweep(episodes=1, sweep={"gravity": (1.0,)})


def test_sweep_cli_writes_its_table(tmp_path, capsys, monkeypatch):
    import json

    import agpnet_taichi.experiments.physics_suite as suite
    from agpnet_taichi.cli import main

    monkeypatch.setattr(suite, "SWEEP", {"repose_angle_deg": (28.0, 36.0)})  # two settings keep it short
    out = tmp_path / "sweep"
    assert main(["fidelity", "--sweep", "--episodes", "1", "--scenario", "init", "--max-actions", "2",
                 "--arch", "cpu", "--out", str(out)]) == 0
    assert "| repose_angle_deg |" in capsys.readouterr().out
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert [r["value"] for r in rows] == [28.0, 36.0]
    assert sorted(p.name for p in out.iterdir()) == ["sweep.json", "sweep.md"]
