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

from core.validation import check_fields, in_range

G = 9.81  # m/s², standard gravity used throughout

Bounds = tuple[float, float]  # (low, high), both included

# The plausible range of each vehicle field (docs/test-runs.md gives the reasons): from the
# smallest tracked carriers to the heaviest crawlers a 200 t bench could hold.
VEHICLE_RANGES: dict[str, Bounds] = {
    "mass": (100.0, 200_000.0),  # kg
    "track_gauge": (0.3, 8.0),  # m
    "sprocket_radius": (0.05, 1.5),  # m
    "cg_height": (0.05, 5.0),  # m
    "contact_length": (0.2, 15.0),  # m
    "track_width": (0.02, 2.0),  # m
    "drag_coefficient": (0.0, 3.0),  # 1
    "frontal_area": (0.01, 60.0),  # m²
    "air_density": (0.5, 2.0),  # kg/m³
    "track_mass": (0.0, 100_000.0),  # kg per track (and less than half the mass)
    "rotating_inertia": (0.0, 1e5),  # kg·m² per side at the sprocket
}
# yaw_inertia against the uniform box m(L² + B²)/12 of the contact footprint
YAW_INERTIA_FACTOR: Bounds = (0.1, 10.0)
# Bekker and Eq. 28 constants: > 0 (k_c, k_phi, E2 also need > 0), at most ~10-20 times the
# stiffest soil of Wong's table (shared/data/bekker-soils.csv)
SOIL_RANGES: dict[str, Bounds] = {
    "k_c": (0.0, 1e6),  # N/m^(n+1), > 0
    "k_phi": (0.0, 1e8),  # N/m^(n+2), > 0
    "n": (0.05, 2.0),  # 1
    "E1": (0.0, 1.5),  # peak friction coefficient, > 0
    "E2": (0.0, 1000.0),  # 1, > 0
}
SOIL_POSITIVE = ("k_c", "k_phi", "E1", "E2")
MAX_NAME_LENGTH = 200  # characters of a name (soil, profile, ...)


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
        check_fields(self, ranges=VEHICLE_RANGES)
        box = self.mass * (self.contact_length**2 + self.track_gauge**2) / 12.0
        low, high = YAW_INERTIA_FACTOR
        in_range("yaw_inertia", self.yaw_inertia, low * box, high * box, unit="kg·m²")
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
        check_fields(self, positive=SOIL_POSITIVE, ranges=SOIL_RANGES)
        if not isinstance(self.name, str) or len(self.name) > MAX_NAME_LENGTH:
            raise ValueError(f"name: must be a text of at most {MAX_NAME_LENGTH} characters")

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
