"""Track–soil interaction: pressure under a track, slip-dependent friction, compaction resistance.

The scalar functions used at every quadrature node of the steady-turn solver are compiled with
numba (``cache=True``: compiled once per machine, then loaded from ``__pycache__``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from core.params import SoilParams
from core.validation import in_range

ArrayLike = float | np.ndarray


def compaction_resistance(
    normal_load: float, contact_length: float, track_width: float, soil: SoilParams
) -> float:
    """Bekker compaction resistance of one track, N.  # Eq. 31

    Wong's form R_c = (W/l)^((n+1)/n) / ((n+1)(k_c + b·k_phi)^(1/n)) for a uniformly
    loaded track of length l and width b (the print divides W by b·l, which is not a force).
    """
    load = in_range("normal_load", normal_load, 0.0)
    length = in_range("contact_length", contact_length, 0.0, low_open=True)
    width = in_range("track_width", track_width, 0.0, low_open=True)
    return compaction_resistance_at(load, length, width, soil.k_c, soil.k_phi, soil.n)


@njit(cache=True)
def compaction_resistance_at(
    normal_load: float,
    contact_length: float,
    track_width: float,
    k_c: float,
    k_phi: float,
    n: float,
) -> float:
    """``compaction_resistance`` unchecked, with the soil's Bekker constants.  # Eq. 31

    Compiled: the steady-turn solver calls it at every evaluation of the balance.
    """
    modulus = (k_c + track_width * k_phi) ** (1.0 / n)
    return (normal_load / contact_length) ** ((n + 1.0) / n) / ((n + 1.0) * modulus)


@njit(cache=True)
def friction_coefficient(slip: float, E1: float, E2: float) -> float:
    """Slip-dependent friction coefficient mu = E1·(1 − exp(−E2·|slip|)).  # Eq. 28

    The print gives mu_x without |slip| (a constant); both directions use the same law here.
    """
    return E1 * (1.0 - np.exp(-E2 * abs(slip)))


@njit(cache=True)
def loaded_range(centre_offset: float, contact_length: float) -> tuple[float, float]:
    """(rear, front) limits of the part of the track that carries load, m, y forward.

    ``centre_offset`` is y0 of Eq. 22: how far the centre of pressure lies behind the middle of
    the track (negative: ahead). The trapezoid of Eq. 25 loads the whole track while
    |y0| <= L/6; beyond, one end lifts and the pressure is a triangle over 3·(L/2 − |y0|).
    """
    half = contact_length / 2.0
    if abs(centre_offset) <= contact_length / 6.0:
        return -half, half
    loaded = 3.0 * (half - abs(centre_offset))
    if centre_offset >= 0:
        return -half, -half + loaded
    return half - loaded, half


@njit(cache=True)
def pressure_at(
    y: float, normal_load: float, centre_offset: float, contact_length: float, track_width: float
) -> float:
    """Ground pressure under a track at longitudinal position y (forward, from mid-track), Pa.

    Trapezoid q = F/(bL)·(1 − 12·y·y0/L²) while |y0| <= L/6 (Eqs. 25–26, with h_c in both
    terms of y0, see Eq. 22), else a triangle with its peak at the loaded end and the same
    resultant and centre. Zero off the track. Compiled: the steady-turn solver calls it for
    every quadrature node. Assumes |y0| < L/2 (see ``pressure`` for the checked version).
    """
    half = contact_length / 2.0
    if abs(y) > half:
        return 0.0
    if abs(centre_offset) <= contact_length / 6.0:
        shape = 1.0 - 12.0 * y * centre_offset / contact_length**2
        return normal_load / (track_width * contact_length) * shape
    loaded = 3.0 * (half - abs(centre_offset))
    loaded_end = -half if centre_offset >= 0 else half
    fraction = 1.0 - abs(y - loaded_end) / loaded
    return 2.0 * normal_load / (track_width * loaded) * max(fraction, 0.0)


def pressure(
    y: ArrayLike,
    normal_load: float,
    centre_offset: float,
    contact_length: float,
    track_width: float,
) -> ArrayLike:
    """``pressure_at`` for a float or an array of positions y, with the offset checked."""
    if abs(centre_offset) >= contact_length / 2.0:
        raise ValueError(
            f"centre_offset: the centre of pressure must lie on the track (|y0| < L/2 = "
            f"{contact_length / 2.0}), got {centre_offset!r}: the vehicle would tip over"
        )
    values = [
        pressure_at(float(position), normal_load, centre_offset, contact_length, track_width)
        for position in np.ravel(y)
    ]
    return values[0] if np.ndim(y) == 0 else np.reshape(values, np.shape(y))
