"""Benchmark: environment actions per second of the vector env, against an older commit in the same run.

    python scripts/bench_env.py                          # default EnvConfig, B in 1, 16, 64, against c53651c
    python scripts/bench_env.py --envs 1,16 --baseline none --variants "taichi fields"
    python scripts/bench_env.py --paper                  # the paper's scale: 600^2-cell view down-sampled to 75^2

Each configuration (backend and storage, B, kind of actions) runs in a child process, once on this checkout and
once on the baseline commit, one after the other (never two at once), so that both see the same machine. The
baseline is checked out with ``git worktree`` into a temporary folder and installed there with ``pip install
--no-deps --target`` (this checkout's dependencies serve both); it is removed at the end.

Actions: ``valid`` pushes 2 m straight ahead and comes back 0.5 m to the side, towards the middle of the site
(every pixel inside the site and no action fails: the measurement asserts it; a working pattern); ``random`` draws both pixels uniformly from the view, so most actions fail at once and
episodes end early: a reset-heavy load, as under a young policy. Episodes follow the default EnvConfig
(``max_actions`` 40) with SAME_STEP autoreset, so resets are part of the figures. Per configuration it prints
actions/s (B x steps / s over the timed steps, after one untimed step that compiles the kernels), the warm
batched reset of all B envs (s), and Taichi kernel launches per step (``kernels.runtime.count_launches``; the
baseline's are counted the same way). The load average is printed before every measurement. ``--repeat N`` runs
each configuration N times on each side, alternating this checkout and the baseline, and reports the best run of
each (the least disturbed by the machine's other load; every run's actions/s is kept in the JSON).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


# ---- one measurement (in a child process) --------------------------------------------------------------------
def working_actions(core) -> np.ndarray:
    """Per env: p 2 m ahead, s back at the episode's starting x, 0.5 m to the side towards the site's middle line,
    so that the machine zig-zags across the piles and stays in the site (no action fails, and the view's pixel
    rounding does not accumulate)."""
    world_to_pixel = _observation().world_to_pixel

    pose = core.believed_pose()
    f = np.column_stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])])
    start_x = np.array([sc.pose[0] for sc in core.scenarios])
    side = np.where(pose[:, 1] < core.config.sim.extent[1] / 2, 0.5, -0.5)
    targets = np.stack([pose[:, :2] + 2.0 * f, np.column_stack([start_x, pose[:, 1] + side])], axis=1)
    px = world_to_pixel(pose, targets, core.config.observation, core.config.sim.cell_size)
    return np.where(px < 0, 0, px)


def _observation():
    """The view's module of the code measured: ``agpnet_taichi.sim.observation``, or ``agpnet_taichi.observation``
    in a baseline from before the sim package."""
    try:
        return importlib.import_module("agpnet_taichi.sim.observation")
    except ModuleNotFoundError:
        return importlib.import_module("agpnet_taichi.observation")


def _launch_counter():
    """This checkout's ``kernels.runtime.count_launches``, loaded from its file, so that a baseline commit's
    launches are counted the same way (the module needs only taichi)."""
    spec = importlib.util.spec_from_file_location("_bench_runtime", ROOT / "kernels" / "runtime.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.count_launches


def measure(spec: dict) -> dict:
    import agpnet_taichi
    from agpnet_taichi import SimConfig
    from agpnet_taichi.env import EnvConfig, GradingVectorEnv
    ObservationConfig = _observation().ObservationConfig

    config = EnvConfig()
    if spec["paper"]:
        config = EnvConfig(sim=SimConfig.small_dozer(shape=(600, 600)), observation=ObservationConfig(view=(600, 600)))
    b, steps = spec["envs"], spec["steps"]
    venv = GradingVectorEnv(b, "init", config, backend=spec["backend"], arch=spec["arch"], storage=spec["storage"])
    rng = np.random.default_rng(0)
    pixels = venv.single_action_space.nvec[0]

    def actions():
        if spec["actions"] == "valid":
            return working_actions(venv.core)
        return rng.integers(0, pixels, size=(b, 2))

    venv.reset(seed=0)
    venv.step(actions())                       # compiles the kernels
    t0 = time.perf_counter()
    venv.reset(seed=1000)
    reset_s = time.perf_counter() - t0
    count_launches = _launch_counter()
    with count_launches() as launches:
        venv.step(actions())
    t0, failed = time.perf_counter(), 0
    for _ in range(steps):
        failed += int(np.sum(venv.step(actions())[4]["failed"]))
    rate = steps * b / (time.perf_counter() - t0)
    if spec["actions"] == "valid" and failed:
        raise RuntimeError(f"{failed} valid actions failed")
    return {"code": str(Path(agpnet_taichi.__file__).parent), "actions_per_s": rate, "reset_s": reset_s,
            "launches_per_step": launches[0]}


# ---- the driver ----------------------------------------------------------------------------------------------
def _baseline_site(commit: str, workdir: Path) -> Path:
    tree, site = workdir / "tree", workdir / "site"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), commit], check=True,
                   capture_output=True)
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target",
                    str(site), str(tree)], check=True, capture_output=True)
    return site


def _run_child(spec: dict, site: Path | None) -> dict:
    env = dict(os.environ)
    if site is not None:
        env["PYTHONPATH"] = str(site)
    out = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], env=env, capture_output=True,
                         text=True, cwd=tempfile.gettempdir())
    if out.returncode:
        raise RuntimeError(f"measurement {spec} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", default="1,16,64", help="vector-env batch sizes")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per measurement")
    ap.add_argument("--variants", default="light,taichi ndarray,taichi fields",
                    help="which of: light, taichi ndarray, taichi fields")
    ap.add_argument("--actions", default="valid,random", help="which of: valid, random")
    ap.add_argument("--baseline", default="c53651c", help="commit to compare with, or 'none'")
    ap.add_argument("--arch", default="cpu", help="cpu, cuda, vulkan, metal or auto")
    ap.add_argument("--paper", action="store_true", help="600^2-cell site and view, down-sampled 2^3 to 75^2")
    ap.add_argument("--repeat", type=int, default=1, help="runs per configuration and side, alternating; the best "
                                                           "is reported")
    ap.add_argument("--json", help="also write the raw figures to this file")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat must be an integer >= 1, got {args.repeat}")
    if args.child:
        print(json.dumps(measure(json.loads(args.child))))
        return 0
    variants = [v.strip() for v in args.variants.split(",")]
    workdir = Path(tempfile.mkdtemp(prefix="bench_env_"))
    rows = []
    try:
        site = None if args.baseline == "none" else _baseline_site(args.baseline, workdir)
        print(f"{os.cpu_count()} CPUs, arch {args.arch}, baseline {args.baseline}, "
              f"{'paper scale' if args.paper else 'default EnvConfig'}", flush=True)
        for variant in variants:
            backend, _, storage = variant.partition(" ")
            for kind in (a.strip() for a in args.actions.split(",")):
                for b in (int(x) for x in args.envs.split(",")):
                    spec = {"backend": backend, "storage": storage or "ndarray", "envs": b, "actions": kind,
                            "steps": args.steps, "arch": args.arch, "paper": args.paper}
                    row = {**spec, "variant": variant, "load": os.getloadavg()[0]}
                    runs = {"now": [], "base": []}
                    for _ in range(args.repeat):
                        runs["now"].append(_run_child(spec, None))
                        if site is not None:
                            runs["base"].append(_run_child(spec, site))
                    for side, done in runs.items():
                        if done:
                            row[side] = max(done, key=lambda run: run["actions_per_s"])
                            row[f"{side}_runs"] = [run["actions_per_s"] for run in done]
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    finally:
        if args.baseline != "none":
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(workdir / "tree")],
                           capture_output=True)
        shutil.rmtree(workdir, ignore_errors=True)
    print(f"\n| env | actions | B | load | actions/s | {args.baseline} | ratio | reset (s) | {args.baseline} | "
          f"launches/step | {args.baseline} |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        now, base = r["now"], r.get("base")
        ratio = f"{now['actions_per_s'] / base['actions_per_s']:.2f}" if base else "-"
        print(f"| {r['variant']} | {r['actions']} | {r['envs']} | {r['load']:.2f} | {now['actions_per_s']:.2f} | "
              f"{base['actions_per_s'] if base else float('nan'):.2f} | {ratio} | {now['reset_s']:.3f} | "
              f"{base['reset_s'] if base else float('nan'):.3f} | {now['launches_per_step']} | "
              f"{base['launches_per_step'] if base else '-'} |")
    single_light = [r.get("base", r["now"])["actions_per_s"] for r in rows
                    if r["variant"] == "light" and r["envs"] == 1 and r["actions"] == "valid"]
    if single_light:
        for r in rows:
            if r["envs"] == 64 and r["actions"] == "valid":
                print(f"{r['variant']} B = 64, valid: {r['now']['actions_per_s'] / single_light[0]:.1f} x the "
                      f"single light env of {args.baseline if args.baseline != 'none' else 'this checkout'}")
    if args.json:
        tmp = Path(args.json).with_suffix(".tmp")
        tmp.write_text(json.dumps(rows, indent=1))
        tmp.replace(args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
