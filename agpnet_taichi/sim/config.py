"""Configuration of the soil simulator: site, soil and machine.

Units are SI (m, s, m^3); angles are degrees here, at the user-facing config, and radians in code.
Every dataclass validates itself on construction, so a bad value fails before any state exists.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from ..checks import positive, require


@dataclass(frozen=True)
class BladeSpec:
    """A straight dozer blade."""

    width: float = 2.44
    """Blade width W (m), across the direction of travel."""
    height: float = 0.84
    """Blade height H_b (m) above the cutting edge; SAE J1265 capacity is 0.8 W H_b^2."""

    def __post_init__(self) -> None:
        positive("blade.width", self.width)
        positive("blade.height", self.height)

    @property
    def j1265_capacity(self) -> float:
        """Rated straight-blade capacity (m^3) after SAE J1265: 0.8 W H_b^2."""
        return 0.8 * self.width * self.height**2


@dataclass(frozen=True)
class MachineSpec:
    """The dozer: blade, geometry and speeds. The pose (x, y, yaw) is the machine's reference point."""

    blade: BladeSpec = field(default_factory=BladeSpec)
    blade_offset: float = 1.8
    """Distance (m) from the reference point forward to the blade's cutting edge."""
    length: float = 3.6
    """Length (m) of the tracks' footprint, for rendering and planning."""
    forward_speed: float = 1.5
    """Forward speed (m/s) with an empty blade."""
    loaded_speed: float = 0.6
    """Forward speed (m/s) with the blade at its J1265 capacity (torque limit); the speed falls linearly with
    load between the two and stays at this value beyond capacity."""
    reverse_speed: float = 2.0
    """Reverse speed (m/s), a constant."""
    turn_rate_deg: float = 30.0
    """Turn rate in place (deg/s), a constant."""
    max_cut_depth: float = 0.3
    """How far (m) the cutting edge can reach below the ground under the reference point (the tracks)."""

    def __post_init__(self) -> None:
        require(isinstance(self.blade, BladeSpec), "machine.blade", "a BladeSpec", self.blade)
        for name in ("blade_offset", "length", "forward_speed", "loaded_speed", "reverse_speed", "turn_rate_deg"):
            positive(f"machine.{name}", getattr(self, name))
        require(self.loaded_speed <= self.forward_speed, "machine.loaded_speed",
                 f"<= machine.forward_speed ({self.forward_speed})", self.loaded_speed)
        require(math.isfinite(self.max_cut_depth) and self.max_cut_depth >= 0, "machine.max_cut_depth",
                 "a finite number >= 0", self.max_cut_depth)

    @property
    def turn_rate(self) -> float:
        """Turn rate (rad/s)."""
        return math.radians(self.turn_rate_deg)

    @classmethod
    def small_dozer(cls) -> MachineSpec:
        """A full-size small crawler dozer (Cat D3 class: 2.44 m x 0.84 m straight blade)."""
        return cls()

    @classmethod
    def prototype(cls, scale: float = 9.0) -> MachineSpec:
        """The paper's 1:9 scaled prototype, from the small dozer by Froude scaling.

        Lengths scale by 1/scale; speeds by 1/sqrt(scale) and turn rates by sqrt(scale), so that a scaled
        leg takes the full-size time divided by sqrt(scale), as gravity-driven soil flow does.
        """
        positive("scale", scale)
        full = cls.small_dozer()
        s, v = 1.0 / scale, 1.0 / math.sqrt(scale)
        return cls(
            blade=BladeSpec(width=full.blade.width * s, height=full.blade.height * s),
            blade_offset=full.blade_offset * s,
            length=full.length * s,
            forward_speed=full.forward_speed * v,
            loaded_speed=full.loaded_speed * v,
            reverse_speed=full.reverse_speed * v,
            turn_rate_deg=full.turn_rate_deg / v,
            max_cut_depth=full.max_cut_depth * s,
        )


@dataclass(frozen=True)
class SimConfig:
    """Site, soil and machine of a simulation. Heights are stored as integer multiples of ``quantum``."""

    shape: tuple[int, int] = (128, 128)
    """Site size in cells (rows along y, columns along x)."""
    cell_size: float = 0.05
    """Cell edge dx (m)."""
    repose_angle_deg: float = 32.0
    """Angle of repose of the soil (deg): dry sand is 30-35, Evesque measured 34 +- 2; 32 is the wedge angle
    that SAE J1265's 0.8 W H_b^2 blade capacity implies."""
    quantum: float = 1e-5
    """One height quantum (m); every transfer moves whole quanta, so mass is conserved exactly."""
    machine: MachineSpec = field(default_factory=MachineSpec.small_dozer)
    slip_sweeps_per_substep: int = 8
    """Slippage sweeps around the blade after each blade sub-step."""
    load_flank: float = 0.5
    """How far past each blade end the load that moves with the blade reaches, as a fraction of the load's
    length H_b / tan(repose): the flanks of a pushed pile are dragged along by the pile before they fall
    behind as windrows."""
    settle_sweeps_after_leg: int = 64
    """Slippage sweeps over a leg's swept area once the leg ends."""
    particle_capacity: int = 4096
    """Particles each environment can hold in flight; spill beyond it stays in place."""
    particle_friction: float | None = None
    """Coulomb friction coefficient of rolling/sliding particles; None uses tan(repose angle)."""
    particle_dt: float = 0.01
    """Integration step (s) of particle transport."""
    spill_speed: float = 0.5
    """Speed (m/s) at which spilled soil leaves the blade, relative to it."""
    gravity: float = 9.81

    def __post_init__(self) -> None:
        shape = tuple(self.shape)
        require(len(shape) == 2 and all(isinstance(n, int) and 3 <= n <= 8192 for n in shape), "shape",
                 "two integers in [3, 8192]", self.shape)
        object.__setattr__(self, "shape", shape)
        positive("cell_size", self.cell_size)
        require(isinstance(self.repose_angle_deg, (int, float)) and 0 < self.repose_angle_deg < 90,
                 "repose_angle_deg", "in (0, 90)", self.repose_angle_deg)
        positive("quantum", self.quantum)
        require(isinstance(self.machine, MachineSpec), "machine", "a MachineSpec", self.machine)
        for name in ("slip_sweeps_per_substep", "settle_sweeps_after_leg"):
            value = getattr(self, name)
            require(isinstance(value, int) and 0 <= value <= 10_000, name, "an integer in [0, 10000]", value)
        require(isinstance(self.particle_capacity, int) and 1 <= self.particle_capacity <= 1 << 20,
                 "particle_capacity", "an integer in [1, 1048576]", self.particle_capacity)
        if self.particle_friction is not None:
            positive("particle_friction", self.particle_friction)
        require(isinstance(self.load_flank, (int, float)) and 0 <= self.load_flank <= 2, "load_flank", "in [0, 2]",
                 self.load_flank)
        for name in ("particle_dt", "spill_speed", "gravity"):
            positive(name, getattr(self, name))

    # Derived quantities, so that no caller recomputes them its own way.
    @property
    def repose_angle(self) -> float:
        return math.radians(self.repose_angle_deg)

    @property
    def friction(self) -> float:
        return math.tan(self.repose_angle) if self.particle_friction is None else self.particle_friction

    @property
    def extent(self) -> tuple[float, float]:
        """Site size (x, y) in metres."""
        return self.shape[1] * self.cell_size, self.shape[0] * self.cell_size

    @property
    def quantum_volume(self) -> float:
        """Volume (m^3) of one quantum over one cell."""
        return self.quantum * self.cell_size**2

    @property
    def load_length(self) -> float:
        """How far ahead of the blade its load can reach (m): a face 1.5 blade heights tall at the repose angle,
        and two cells."""
        return 1.5 * self.machine.blade.height / math.tan(self.repose_angle) + 2 * self.cell_size

    @property
    def load_half_width(self) -> float:
        """Half the width (m) of the load that moves with the blade: the blade's half width and a flank."""
        return self.machine.blade.width / 2 + self.load_flank * self.machine.blade.height / math.tan(self.repose_angle)

    def quanta(self, metres: float) -> int:
        """A length in whole quanta."""
        return int(round(metres / self.quantum))

    def repose_thresholds(self) -> tuple[int, int]:
        """Largest stable height difference, in quanta, to an axis and to a diagonal neighbour."""
        t = math.tan(self.repose_angle) * self.cell_size / self.quantum
        return int(round(t)), int(round(t * math.sqrt(2.0)))

    def with_(self, **changes) -> SimConfig:
        return replace(self, **changes)

    @classmethod
    def small_dozer(cls, shape: tuple[int, int] = (128, 128), cell_size: float = 0.05, **kw) -> SimConfig:
        """A full-size small dozer on a site of ``shape`` cells of ``cell_size`` metres."""
        return cls(shape=shape, cell_size=cell_size, machine=MachineSpec.small_dozer(), **kw)

    @classmethod
    def prototype(cls, shape: tuple[int, int] = (100, 150), cell_size: float = 0.01, **kw) -> SimConfig:
        """The 1:9 prototype in a 1.5 m x 1.0 m sandbox at 1 cm cells."""
        return cls(shape=shape, cell_size=cell_size, machine=MachineSpec.prototype(), **kw)
