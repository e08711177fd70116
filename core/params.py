"""Vehicle and soil parameters, in SI units, validated on construction.

Sources of the values in ``PAPER_VEHICLE`` and ``PAPER_SOIL`` (paper §3):

======================  ==========  ==================================================
field                   value       source
======================  ==========  ==================================================
mass                    38 000 kg   paper §3 ("weight of the vehicle is 38 tons")
track_gauge (B)         3.5 m       paper §3 ("width of the vehicle"; used as the
                                    distance between track centrelines, Eqs. 13-19)
sprocket_radius (r)     0.286 m     paper §3
cg_height (h_c)         1.25 m      paper §3
contact_length (L)      5 m         paper §3 ("track length", the ground contact)
track_width (b)         0.4 m       paper §3
yaw_inertia (J_z)       m(L²+B²)/12 default: uniform box of the contact footprint
drag_coefficient        1.0         default: bluff tracked hull (C_D 0.8-1.2)
frontal_area            8.0 m²      default: ~3.5 m wide × ~2.3 m high
air_density             1.225       ISA sea level
track_mass              2 000 kg    default, per track (~5 % of mass per side)
rotating_inertia        60 kg·m²    default, per side, referred to the sprocket:
                                    sprocket, idler, six road wheels
k_c                     13.19 kN/m^(n+1)   paper §3
k_phi                   692.5 kN/m^(n+2)   paper §3 (Wong's table prints 692.15)
n                       0.5         paper §3
E1, E2                  0.44, 20    paper §3 (Eq. 28 friction constants)
======================  ==========  ==================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

G = 9.81  # m/s², standard gravity used throughout


def _check_positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name}: must be a finite number, got {value!r}")
        if value <= 0:
            raise ValueError(f"{name}: must be > 0, got {value!r}")


@dataclass(frozen=True)
class VehicleParams:
    """A tracked vehicle, SI units (kg, m, kg·m²)."""

    mass: float
    track_gauge: float
    sprocket_radius: float
    cg_height: float
    contact_length: float
    track_width: float
    yaw_inertia: float | None = None  # None → m(L² + B²)/12
    drag_coefficient: float = 1.0
    frontal_area: float = 8.0
    air_density: float = 1.225
    track_mass: float = 2000.0  # per track
    rotating_inertia: float = 60.0  # per side, referred to the sprocket

    def __post_init__(self) -> None:
        if self.yaw_inertia is None:
            box = self.mass * (self.contact_length**2 + self.track_gauge**2) / 12.0
            object.__setattr__(self, "yaw_inertia", box)
        _check_positive(
            self,
            "mass",
            "track_gauge",
            "sprocket_radius",
            "cg_height",
            "contact_length",
            "track_width",
            "yaw_inertia",
            "frontal_area",
            "air_density",
        )
        for name in ("drag_coefficient", "track_mass", "rotating_inertia"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        if self.track_width >= self.track_gauge:
            raise ValueError(
                f"track_width: must be smaller than track_gauge ({self.track_gauge} m) "
                f"or the tracks overlap, got {self.track_width}"
            )
        if self.track_mass * 2 >= self.mass:
            raise ValueError(
                f"track_mass: two tracks must weigh less than mass, got {self.track_mass}"
            )

    @property
    def drag_area(self) -> float:
        """C_D·A in m²."""
        return self.drag_coefficient * self.frontal_area

    def replace(self, **changes: float) -> VehicleParams:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        if "yaw_inertia" not in changes and (
            "mass" in changes or "contact_length" in changes or "track_gauge" in changes
        ):
            values["yaw_inertia"] = None  # keep the default tied to the new geometry
        values.update(changes)
        return VehicleParams(**values)


@dataclass(frozen=True)
class SoilParams:
    """Bekker pressure-sinkage parameters and the paper's friction constants (Eq. 28).

    k_c in N/m^(n+1), k_phi in N/m^(n+2), n dimensionless; E1 is the peak friction
    coefficient, E2 how fast friction builds up with slip.
    """

    k_c: float
    k_phi: float
    n: float
    E1: float
    E2: float
    name: str = ""

    def __post_init__(self) -> None:
        _check_positive(self, "k_c", "k_phi", "n", "E1", "E2")
        if self.E1 > 1.5:
            raise ValueError(f"E1: peak friction coefficient must be <= 1.5, got {self.E1}")

    @property
    def max_slope(self) -> float:
        """Steepest slope (rad) whose downhill pull the peak friction E1 can hold at all."""
        return math.atan(self.E1)


PAPER_VEHICLE = VehicleParams(
    mass=38_000.0,
    track_gauge=3.5,
    sprocket_radius=0.286,
    cg_height=1.25,
    contact_length=5.0,
    track_width=0.4,
)

PAPER_SOIL = SoilParams(
    k_c=13.19e3, k_phi=692.5e3, n=0.5, E1=0.44, E2=20.0, name="clayey soil (paper §3)"
)
