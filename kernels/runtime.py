"""Taichi initialization: once per process, lazily, on an explicitly chosen architecture.

``ti.init(arch=ti.gpu)`` segfaults on machines without a GPU, so the GPU backends are probed one by one with
``is_arch_supported`` and the CPU is the fallback.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Callable, Sequence

import taichi as ti
from taichi.graph import Graph
from taichi.lang.kernel_impl import Kernel
from taichi.lang.misc import is_arch_supported

ARCHS = ("auto", "cpu", "cuda", "vulkan", "metal")
_GPU_ORDER = ("cuda", "vulkan", "metal")
_TI_ARCH = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan, "metal": ti.metal}
_state: dict = {"arch": None, "threads": None}
serial = False
"""Whether the kernels' top-level loops run serially: every one of them is preceded by
``ti.loop_config(serialize=runtime.serial)``, read when the kernel compiles, after ``init`` set it. True on the
CPU with one thread, where the thread pool cannot share a loop yet still dispatches it (about 20 us a parallel
loop here, against a few us for a serial one, and a sub-step runs some 30 loops). The results are the same bits
either way, as for any thread count: no kernel's result depends on the order of a loop's iterations
(tests/test_mass_determinism.py compares a run on one thread with one on two)."""


def _supported(name: str) -> bool:
    try:
        return bool(is_arch_supported(_TI_ARCH[name]))
    except Exception:  # a broken driver counts as absent
        return False


def resolve_arch(arch: str = "auto") -> str:
    """The architecture ``arch`` runs on here: the first supported GPU for "auto", cpu as the fallback."""
    if arch not in ARCHS:
        raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
    if arch == "cpu":
        return "cpu"
    candidates = _GPU_ORDER if arch == "auto" else (arch,)
    for name in candidates:
        if _supported(name):
            return name
    if arch != "auto":
        warnings.warn(f"arch={arch!r} is not available on this machine; falling back to cpu", RuntimeWarning,
                      stacklevel=3)
    return "cpu"


def init(arch: str = "auto", cpu_threads: int | None = None) -> str:
    """Initialize Taichi once and return the architecture in use ("cpu", "cuda", "vulkan" or "metal").

    Taichi is process-global: the first call decides. A later call asking for another architecture keeps the
    first one and warns. ``cpu_threads`` (or the environment variable AGPNET_CPU_THREADS) bounds the CPU
    threads; results are bit-identical for any thread count. On the CPU with one thread the kernels' loops run
    serially (``serial``).
    """
    chosen = resolve_arch(arch)
    if cpu_threads is None and os.environ.get("AGPNET_CPU_THREADS"):
        cpu_threads = int(os.environ["AGPNET_CPU_THREADS"])
    if cpu_threads is not None and not (isinstance(cpu_threads, int) and cpu_threads >= 1):
        raise ValueError(f"cpu_threads must be an integer >= 1, got {cpu_threads!r}")
    if _state["arch"] is not None:
        if arch != "auto" and chosen != _state["arch"]:
            warnings.warn(f"Taichi already runs on {_state['arch']}; arch={arch!r} ignored", RuntimeWarning,
                          stacklevel=2)
        return _state["arch"]
    options = {"arch": _TI_ARCH[chosen], "default_ip": ti.i32, "default_fp": ti.f32, "log_level": ti.WARN,
               "offline_cache": True}
    if cpu_threads is not None:
        options["cpu_max_num_threads"] = cpu_threads
    ti.init(**options)
    _state["arch"], _state["threads"] = chosen, cpu_threads
    global serial
    serial = serial_loops(chosen, cpu_threads)
    return chosen


def serial_loops(arch: str, cpu_threads: int | None) -> bool:
    """``serial``'s rule: Taichi on the CPU with one thread (``cpu_threads``, or this machine's cores if None)."""
    return arch == "cpu" and (cpu_threads or os.cpu_count() or 1) == 1


def current_arch() -> str | None:
    """The architecture Taichi was initialized on, or None before the first simulator exists."""
    return _state["arch"]


class Launches:
    """A fixed sequence of kernel launches whose arguments are named: ``run(values)`` launches
    ``kernel(*(values[name] for name in names))`` for each ``(kernel, names)`` of ``steps`` in order.

    With ``graph`` (every array argument an ndarray) the sequence is compiled once, on its first run, into a
    Taichi compute graph: a run is then one host call that binds the arguments in C++ (about 10 us a kernel on
    this CPU against about 100 us for a launch from Python, where each argument is checked and converted), and
    on a GPU one submission. Fields cannot be a graph's arguments (they are template arguments), so with
    ``graph`` false the kernels are launched one by one, with the same arguments and the same results."""

    def __init__(self, steps: Sequence[tuple[Callable, Sequence[str]]], graph: bool):
        self.steps = [(kernel, tuple(names)) for kernel, names in steps]
        self.names = tuple(dict.fromkeys(name for _, names in self.steps for name in names))
        self.graph = graph
        self._compiled: Graph | None = None

    def _compile(self) -> Graph:
        """The graph: one graph argument per name, typed by the kernels' annotations (which must agree)."""
        args: dict = {}
        builder = ti.graph.GraphBuilder()
        for kernel, names in self.steps:
            params = kernel._primal.arguments
            if len(params) != len(names):
                raise ValueError(f"{kernel.__name__} takes {len(params)} arguments, {len(names)} named")
            for param, name in zip(params, names):
                ann = param.annotation
                arg = (ti.graph.Arg(ti.graph.ArgKind.NDARRAY, name, dtype=ann.dtype, ndim=ann.ndim)
                       if hasattr(ann, "ndim") else ti.graph.Arg(ti.graph.ArgKind.SCALAR, name, dtype=ann))
                kind = ann.to_string() if hasattr(ann, "to_string") else repr(ann)
                known = args.setdefault(name, (arg, kind))
                if known[1] != kind:
                    raise ValueError(f"argument {name!r} is {known[1]} in one kernel and {kind} in another")
            builder.dispatch(kernel, *(args[name][0] for name in names))
        return builder.compile()

    def compile(self) -> None:
        """Compile the graph now, if it is one and not yet compiled (else ``run`` does on its first call)."""
        if self.graph and self._compiled is None:
            self._compiled = self._compile()

    def run(self, values: dict) -> None:
        if not self.graph:
            for kernel, names in self.steps:
                kernel(*(values[name] for name in names))
            return
        self.compile()
        self._compiled.run({name: values[name] for name in self.names})


@contextlib.contextmanager
def count_launches():
    """Count the host calls that launch Taichi kernels in a ``with`` block: each kernel launch (Taichi's own
    fill and copies to and from numpy included) and each run of a compute graph (``Launches``), which launches
    its kernels in one call: ``with count_launches() as n: ...; n[0]``. For tests and benchmarks of the launch
    budget."""
    counter = [0]
    launch, run = Kernel.launch_kernel, Graph.run

    def counted(self, *args, **kwargs):
        counter[0] += 1
        return launch(self, *args, **kwargs)

    def counted_run(self, *args, **kwargs):
        counter[0] += 1
        return run(self, *args, **kwargs)

    Kernel.launch_kernel, Graph.run = counted, counted_run
    try:
        yield counter
    finally:
        Kernel.launch_kernel, Graph.run = launch, run
