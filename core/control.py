"""Lower-layer control of the bench (paper §5, §6): what each load motor is told to do.

Each side of the bench is a shaft: the vehicle's drive unit pushes T_e into it (torque flange),
the load motor brakes it with T_r, the bench's own inertia J_b and friction T_d sit in between
(Eq. 8: T_e = T_r + T_d + J_b·a). The upper layer supplies, per side, the speed the sprocket
should have one upper-layer step ahead (ω*(n+1), Eq. 7); this module turns it into a load-motor
torque command at the lower-layer rate (1 kHz). The loop passes the latest ω*(n+1) at every
lower-layer step (held between upper-layer steps); the tracker's reach time (25 ms) is longer
than the upper-layer step (10 ms), so it smooths that staircase itself.

- ``SpeedTracker``: speed tracking, the paper's method (§6): feedforward + PI + disturbance
  observer, torque limit with anti-windup.
- ``TorqueModeController``: the alternative, torque-mode inertia compensation of Eq. 9.
- ``CrossCoupler``: cross-coupling compensation C_cross(s) = (2.2 s + 15)/s (Eq. 51) on the sync
  error, general (different-speed, Figure 11) form; equal targets give the Figure 9 form.
- ``LowerLayer``: both sides and the coupler behind one ``step``.

Sign convention (core/bench_interface.py): a positive command brakes the vehicle. The per-step
arithmetic is compiled with numba (``cache=True``), so that a whole lower-layer step of both
sides costs well under a microsecond besides the call.

One piece, though long: the trackers, the coupler and their compiled kernels share one state
layout (the arrays numba steps), so they change together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numba import njit

from core.pair import Pair, tuple_new
from core.validation import check_fields, check_flag, finite, in_range, one_of


def _clip(value: float, limit: float) -> float:
    return limit if value > limit else -limit if value < -limit else value


# --- configuration ------------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchModel:
    """What the controllers know of one side of the bench (nominal values, referred to the
    sprocket). Defaults: a bench for the paper's 30-38 t vehicles (torques 5-30 kN·m)."""

    inertia: float = 40.0  # kg·m², J_b of Eq. 8: load motor + gearbox + through-wall shaft
    viscous_friction: float = 0.0  # N·m·s/rad, modelled part of T_d (Eq. 8); the DOB gets the rest
    coulomb_friction: float = 0.0  # N·m, modelled part of T_d
    friction_smoothing_speed: float = 0.1  # rad/s, Coulomb term ramps over ±this (no chatter at 0)
    max_torque: float = 40_000.0  # N·m, load motor limit at the sprocket (commands clip to ±)

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("inertia", "friction_smoothing_speed", "max_torque"),
            non_negative=("viscous_friction", "coulomb_friction"),
        )

    def friction_torque(self, speed: float) -> float:
        """Modelled T_d(ω) (Eq. 8): viscous + Coulomb, the Coulomb part smoothed through zero."""
        ramp = speed / self.friction_smoothing_speed
        ramp = 1.0 if ramp > 1.0 else -1.0 if ramp < -1.0 else ramp
        return self.viscous_friction * speed + self.coulomb_friction * ramp


@dataclass(frozen=True)
class SpeedTrackingGains:
    """Gains of one side's speed tracker; defaults sized for ``BenchModel()`` (J_b = 40 kg·m²)
    at 1 kHz behind a load motor with ~2 ms lag and ~1 ms transport delay. Scale kp, ki with J_b.

    - Proportional action J_b/reach_time + kp = 1.6 kN·m/(rad/s), a crossover of 40 rad/s,
      well below what the motor's lag and delay would allow one side alone (~230 rad/s),
      because cross-coupling with Eq. 51's Kp = 2.2 multiplies the loop gain of the left-right
      difference by up to 1 + 2·2.2 = 5.4, and that loop must stay well damped too. Measured on
      the test plant (tests/test_control.py) with cross-coupling on: the difference loop rings
      from ~3 kN·m/(rad/s) (reach_time = 10 ms, one upper-layer step, gives 4 kN·m/(rad/s) and
      rings) and is unstable at 5.6 kN·m/(rad/s); 1.6 leaves a gain margin of ~3.5. It also
      gives a speed response time constant of 25 ms (paper, Figure 14C: 25.4 ms mean).
    - kp = 0: the feedforward's ω(n) already is the proportional term; kp adds to it.
    - ki small: the observer already removes constant disturbances; the integrator only takes
      out what is left (the lag a·reach_time on a long ramp) with time constant K/ki = 3.2 s
      (K = J_b/reach_time + kp), and it is kept small because a PI on an inertia overshoots a
      step by about ki·J_b/K² of the step (0.8 % here) and hands that back over K/ki.
    - dob_cutoff_hz = 1 Hz: the observer is there for slow lumped torques (friction, sensor
      bias, inertia error; time constant 0.16 s). It differentiates the measured speed, so its
      noise gain is J_b·2π·f_c; a fast observer also eats the difference loop's margin (with
      20 Hz it is unstable at 4 kN·m/(rad/s) already), and it rejects a one-sided torque
      disturbance inside that side before cross-coupling can act. Measured, 500 N·m pulse on
      the left (Figure 10A), peak sync error without → with cross-coupling: 0.23 → 0.074 rad/s
      at 1 Hz, 0.15 → 0.064 at 5 Hz, 0.08 → 0.054 at 20 Hz, 0.30 → 0.069 with the observer off.
    """

    reach_time: float = 0.025  # s, Δt of the feedforward J_b·(ω*(n+1) − ω(n))/Δt (see step())
    kp: float = 0.0  # N·m/(rad/s), proportional feedback on top of the feedforward's J_b/Δt
    ki: float = 500.0  # N·m/rad, integral feedback
    anti_windup: bool = True  # conditional integration: hold I while the command clips
    dob_enabled: bool = True
    dob_cutoff_hz: float = 1.0  # Hz, Q-filter cut-off of the disturbance observer

    def __post_init__(self) -> None:
        check_flag("anti_windup", self.anti_windup)
        check_flag("dob_enabled", self.dob_enabled)
        check_fields(self, positive=("reach_time", "dob_cutoff_hz"), non_negative=("kp", "ki"))


@dataclass(frozen=True)
class TorqueModeGains:
    """Torque-mode inertia compensation (Eq. 9). The acceleration estimate is the measured
    speed's difference quotient through a first-order low-pass.

    The filter is what keeps this stable: the loop "shaft acceleration → (J_equ − J_b)·â →
    shaft" has a gain (J_equ − J_b)/J_b, about 38 for the paper's vehicles on this bench, so the
    filter must roll off long before the motor's lag and delay turn the phase. On a 40 kg·m²
    shaft with 2 ms lag + 1 ms delay and J_equ = 1550 kg·m² the loop is stable with a 3 Hz
    cut-off and unstable with 4 Hz; the limit scales with J_b/(J_equ − J_b). Above the cut-off
    the shaft shows only J_b, which is why the paper uses speed tracking (§6).
    """

    acceleration_cutoff_hz: float = 1.0

    def __post_init__(self) -> None:
        check_fields(self, positive=("acceleration_cutoff_hz",))


@dataclass(frozen=True)
class CrossCouplingGains:
    """Cross-coupling compensation C_cross(s) = kp + ki/s on the sync error (Eq. 51).

    Units: the input is the sync error in rad/s and the output a correction of the two speed
    references in rad/s, so kp is dimensionless and ki is in 1/s. That is the reading of Eq. 51
    chosen here: the paper applies the compensation "to the speed loop of motor 1/2" (§5.1), and
    with 2.2 and 15 a correction in N·m would be about 1 N·m against kN·m torques, i.e. nothing.
    """

    enabled: bool = True
    kp: float = 2.2  # Eq. 51
    ki: float = 15.0  # 1/s, Eq. 51
    max_correction: float = 1.0  # rad/s, clamp of the correction (≈6 % of 17.5 rad/s)
    anti_windup: bool = True  # stop integrating while the correction is clamped

    def __post_init__(self) -> None:
        check_flag("enabled", self.enabled)
        check_flag("anti_windup", self.anti_windup)
        check_fields(self, positive=("max_correction",), non_negative=("kp", "ki"))


ControlMode = Literal["speed", "torque"]


@dataclass(frozen=True)
class LowerLayerConfig:
    """Everything the lower layer needs; the same bench model and gains serve both sides."""

    dt: float = 0.001  # s, lower-layer step (1 kHz)
    mode: ControlMode = "speed"  # "speed": speed tracking (§6); "torque": Eq. 9
    bench: BenchModel = field(default_factory=BenchModel)
    tracking: SpeedTrackingGains = field(default_factory=SpeedTrackingGains)
    torque_mode: TorqueModeGains = field(default_factory=TorqueModeGains)
    cross_coupling: CrossCouplingGains = field(default_factory=CrossCouplingGains)

    def __post_init__(self) -> None:
        check_fields(self, positive=("dt",))
        one_of("mode", self.mode, ("speed", "torque"))
        for name, kind in (
            ("bench", BenchModel),
            ("tracking", SpeedTrackingGains),
            ("torque_mode", TorqueModeGains),
            ("cross_coupling", CrossCouplingGains),
        ):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name}: must be a {kind.__name__}")


def _low_pass_pole(cutoff_hz: float, dt: float) -> float:
    """Pole of a first-order low-pass discretised exactly (step invariant): y += (1−a)(x − y)."""
    return math.exp(-2.0 * math.pi * cutoff_hz * dt)


# --- speed tracking -----------------------------------------------------------------------------


# The per-step arithmetic of the speed trackers and the cross-coupler is compiled (numba): the
# loop runs it 1000 times per simulated second, and one compiled call for both sides and the
# coupler costs a fifth of the same arithmetic in Python. State and gains live in float arrays
# so that the classes below and LowerLayer share the one implementation.

# a tracker's state row
_TRACKER_STATE = 6
_I, _D, _U, _W0, _T0, _STARTED = range(_TRACKER_STATE)
# a tracker's gains row
_TRACKER_GAINS = 13
(_G_INERTIA, _G_VISCOUS, _G_COULOMB, _G_SMOOTHING, _G_FRICTION, _G_MAX, _G_INV_REACH, _G_KP,
 _G_DT_KI, _G_ANTI_WINDUP, _G_DOB, _G_Q_POLE, _G_DT) = range(_TRACKER_GAINS)  # fmt: skip
# the coupler's state row and gains row
_CI, _CC = range(2)
_C_ENABLED, _C_KP, _C_KI_DT, _C_MAX, _C_ANTI_WINDUP = range(5)


@njit(cache=True)
def _friction(g, speed):
    """BenchModel.friction_torque from a gains row."""
    ramp = speed / g[_G_SMOOTHING]
    ramp = 1.0 if ramp > 1.0 else -1.0 if ramp < -1.0 else ramp
    return g[_G_VISCOUS] * speed + g[_G_COULOMB] * ramp


@njit(cache=True)
def _track(s, g, target_next, speed, sprocket_torque):
    """SpeedTracker.step on state row s with gains row g (see SpeedTracker)."""
    inertia, friction = g[_G_INERTIA], g[_G_FRICTION] != 0.0
    if g[_G_DOB] != 0.0 and s[_STARTED] != 0.0:
        prev_speed = s[_W0]
        mean_torque = 0.5 * (sprocket_torque + s[_T0])
        acceleration = (speed - prev_speed) / g[_G_DT]
        raw = mean_torque - s[_U] - inertia * acceleration
        if friction:
            raw -= _friction(g, 0.5 * (speed + prev_speed))  # at the interval's mean speed
        s[_D] = raw + g[_G_Q_POLE] * (s[_D] - raw)
    error = target_next - speed
    feedforward = sprocket_torque - inertia * error * g[_G_INV_REACH]
    if friction:
        feedforward -= _friction(g, speed)  # Eq. 8 with a_r = (ω* − ω)/Δt
    wanted = feedforward - s[_D] - (g[_G_KP] * error + s[_I])
    limit = g[_G_MAX]
    command = limit if wanted > limit else -limit if wanted < -limit else wanted
    # I enters u with a minus sign: a positive error lowers u. Anti-windup: no integration
    # in a step where the command clips and the error would push it further out.
    if g[_G_ANTI_WINDUP] == 0.0 or command == wanted or (wanted > limit) == (error > 0.0):
        s[_I] += g[_G_DT_KI] * error  # forward Euler
    s[_U] = command
    s[_W0] = speed
    s[_T0] = sprocket_torque
    s[_STARTED] = 1.0
    return command


@njit(cache=True)
def _couple(s, g, error):
    """CrossCoupler.correct on state row s with gains row g (see CrossCoupler)."""
    if g[_C_ENABLED] == 0.0:
        return 0.0
    proportional = g[_C_KP] * error
    previous = s[_CI]
    integrator = previous + g[_C_KI_DT] * error  # backward Euler
    limit = g[_C_MAX]
    if g[_C_ANTI_WINDUP] != 0.0:  # integrate up to the clamp at most, never back from it
        if error > 0.0 and proportional + integrator > limit:
            integrator = max(previous, min(integrator, limit - proportional))
        elif error < 0.0 and proportional + integrator < -limit:
            integrator = min(previous, max(integrator, -limit - proportional))
    s[_CI] = integrator
    total = proportional + integrator
    s[_CC] = limit if total > limit else -limit if total < -limit else total
    return s[_CC]


@njit(cache=True)
def _references(out, cs, cg, couple, target_l, target_r, speed_l, speed_r):
    """Stage 1 into out[0:2] (references) and out[4:6] (sync error, correction)."""
    error = (speed_l - target_l) - (speed_r - target_r)  # sync_error(), written out
    c = _couple(cs, cg, error) if couple else 0.0
    out[0], out[1], out[4], out[5] = target_l - c, target_r + c, error, c


@njit(cache=True)
def _commands(out, ls, rs, g, reference_l, reference_r, speed_l, speed_r, torque_l, torque_r):
    """Stage 2 in speed mode into out[2:4] (commands) and out[6:8] (observer estimates)."""
    out[2] = _track(ls, g, reference_l, speed_l, torque_l)
    out[3] = _track(rs, g, reference_r, speed_r, torque_r)
    out[6], out[7] = ls[_D], rs[_D]


@njit(cache=True)
def _cycle(state, gains, target_l, target_r, speed_l, speed_r, torque_l, torque_r):
    """Both stages in speed mode on LowerLayer's state and gains (rows: outputs, left tracker,
    right tracker, coupler); the eight outputs in CYCLE_OUTPUTS order, or None when an input
    is not finite (nothing is changed then)."""
    if not math.isfinite(target_l + target_r + speed_l + speed_r + torque_l + torque_r):
        return None
    out = state[0]
    _references(out, state[3], gains[1], True, target_l, target_r, speed_l, speed_r)
    _commands(out, state[1], state[2], gains[0], out[0], out[1], speed_l, speed_r, torque_l,
              torque_r)
    return (out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7])


def _tracker_gains(gains: SpeedTrackingGains, bench: BenchModel, dt: float) -> np.ndarray:
    has_friction = bench.viscous_friction != 0.0 or bench.coulomb_friction != 0.0
    row = np.zeros(_TRACKER_GAINS)
    row[[_G_INERTIA, _G_VISCOUS, _G_COULOMB, _G_SMOOTHING, _G_FRICTION, _G_MAX]] = (
        bench.inertia, bench.viscous_friction, bench.coulomb_friction,
        bench.friction_smoothing_speed, float(has_friction), bench.max_torque)  # fmt: skip
    row[[_G_INV_REACH, _G_KP, _G_DT_KI, _G_ANTI_WINDUP, _G_DOB, _G_Q_POLE, _G_DT]] = (
        1.0 / gains.reach_time, gains.kp, dt * gains.ki, float(gains.anti_windup),
        float(gains.dob_enabled), _low_pass_pole(gains.dob_cutoff_hz, dt), dt)  # fmt: skip
    return row


class SpeedTracker:
    """One side's speed tracking (§6): from ω*(n+1), ω(n) and T_e(n) to the torque command u(n).

    u = T_e − J_b·(ω* − ω)/Δt − T_d,model(ω) − d̂ − (kp·e + I),  e = ω* − ω,  clipped to ±T_max.

    - Feedforward (Eq. 8 solved for T_r): the torque that brings the shaft to ω* in Δt =
      ``reach_time``. Δt is not the 1 ms sample: the ω(n) in it makes it a proportional gain
      J_b/Δt, and J_b/1 ms (deadbeat) is unstable behind a 2 ms motor lag.
    - Disturbance observer: d = T_e − T_r − J_b·ω̇ − T_d,model is what Eq. 8 leaves unexplained
      (friction error, inertia error, torque-sensor bias, the motor's lag). Per sample it is
      measured over the last interval from the mean T_e, the command applied over it (after the
      clip, so the observer never winds up) and the speed's difference quotient, then passed
      through the Q-filter, a first-order low-pass discretised exactly (step invariant).
    - PI on e, the integrator in forward Euler (I(n) is used, then updated with e(n)), with
      conditional integration as anti-windup: I holds in a step where the command clips and e
      would drive it further into the limit. (Back-calculation was tried: while clipping it
      lets I absorb the huge proportional excess of a large error, and after the saturation
      that I holds the shaft off target for seconds.) Nothing else holds state that could
      wind up.
    """

    __slots__ = ("_state", "_gains")

    def __init__(self, gains: SpeedTrackingGains, bench: BenchModel, dt: float = 0.001) -> None:
        in_range("dt", dt, 0.0, low_open=True)
        self._gains = _tracker_gains(gains, bench, dt)
        self._state = np.zeros(_TRACKER_STATE)

    def reset(self) -> None:
        """Back to the state at construction: no integral, no disturbance estimate, no history."""
        self._state[:] = 0.0

    @property
    def integrator(self) -> float:
        """I (N·m)."""
        return float(self._state[_I])

    @property
    def disturbance_estimate(self) -> float:
        """d̂ (N·m, positive: brakes the shaft, like friction)."""
        return float(self._state[_D])

    @property
    def command(self) -> float:
        """The last (clipped) command (N·m)."""
        return float(self._state[_U])

    def step(self, target_next: float, speed: float, sprocket_torque: float) -> float:
        """Torque command (N·m, positive brakes) for target ω*(n+1), measured ω(n) and T_e(n)."""
        return _track(self._state, self._gains, float(target_next), float(speed),
                      float(sprocket_torque))


# --- torque mode: inertia compensation (Eq. 9) --------------------------------------------------


def inertia_compensation_torque(
    road_load_torque: float, equivalent_inertia: float, bench_inertia: float, acceleration: float
) -> float:
    """Load-motor torque that makes the bench feel like the road (Eq. 9).

    T_r = T_l + (J_equ − J_b)·a_d, with T_l = T_s + T_w + T_f the road load at the sprocket
    (Eq. 6) and a_d the sprocket's angular acceleration. Eq. 9 as printed lists only T_f + T_w;
    substituting Eq. 8 into Eq. 1 keeps the slope term T_s too, so the whole T_l is used. The
    bench's own losses T_d (also dropped in the print) are subtracted by the caller, who knows
    the bench model (``TorqueModeController``).
    """
    return road_load_torque + (equivalent_inertia - bench_inertia) * acceleration


class TorqueModeController:
    """One side in torque mode: u = Eq. 9 with a filtered acceleration, minus modelled T_d.

    â is the speed's difference quotient through a first-order low-pass (exact discretisation);
    the filter is the only state and it filters measurements, so nothing can wind up when the
    command clips.
    """

    __slots__ = ("_bench", "_pole", "_dt", "acceleration_estimate", "command", "_prev_speed",
                 "_started")  # fmt: skip

    def __init__(self, gains: TorqueModeGains, bench: BenchModel, dt: float = 0.001) -> None:
        in_range("dt", dt, 0.0, low_open=True)
        self._bench = bench
        self._pole = _low_pass_pole(gains.acceleration_cutoff_hz, dt)
        self._dt = dt
        self.reset()

    def reset(self) -> None:
        self.acceleration_estimate = 0.0  # rad/s²
        self.command = 0.0  # N·m
        self._prev_speed = 0.0
        self._started = False

    def step(self, road_load_torque: float, equivalent_inertia: float, speed: float) -> float:
        """Torque command (N·m) for this side's road load T_l and J_equ at measured speed ω(n)."""
        if self._started:
            raw = (speed - self._prev_speed) / self._dt
            self.acceleration_estimate = raw + self._pole * (self.acceleration_estimate - raw)
        self._prev_speed = speed
        self._started = True
        bench = self._bench
        wanted = inertia_compensation_torque(
            road_load_torque, equivalent_inertia, bench.inertia, self.acceleration_estimate
        ) - bench.friction_torque(speed)  # Eq. 8: the bench's own losses already brake
        self.command = _clip(wanted, bench.max_torque)
        return self.command


# --- cross-coupling compensation (§5.1-5.2, Eq. 51) ---------------------------------------------


def sync_error(target: Pair, speed: Pair) -> float:
    """ε = (ω_l − ω_l*) − (ω_r − ω_r*): the difference of the two sides' tracking errors (§5.2,
    Figure 11). With equal targets it is ω_l − ω_r, the equal-speed form of §5.1 (Figure 9)."""
    return (speed[0] - target[0]) - (speed[1] - target[1])


class CrossCoupler:
    """PI C_cross(s) = kp + ki/s (Eq. 51) from the sync error to a speed correction c (rad/s).

    The references become ω_ref,l = ω_l* − c and ω_ref,r = ω_r* + c: with ε > 0 the left side is
    ahead of its target relative to the right, so it gets the negative compensation (§5.1).

    Discretisation: backward Euler for the integrator, I(n) = I(n−1) + ki·dt·ε(n), so the current
    error acts at once and no past error needs storing; at 1 kHz with ki = 15/s it differs from
    Tustin by a phase of ki·dt/2 ≈ 0.4°. Anti-windup (conditional integration): c is clamped to
    ±max_correction and the integrator stops where kp·ε + I reaches the clamp; it is never
    pulled back from its value either, so when kp·ε alone exceeds the clamp, I just holds.
    """

    __slots__ = ("_state", "_gains")

    def __init__(self, gains: CrossCouplingGains, dt: float = 0.001) -> None:
        in_range("dt", dt, 0.0, low_open=True)
        self._gains = np.array([float(gains.enabled), gains.kp, gains.ki * dt,
                                gains.max_correction, float(gains.anti_windup)])
        self._state = np.zeros(2)

    def reset(self) -> None:
        self._state[:] = 0.0

    @property
    def integrator(self) -> float:
        """I (rad/s)."""
        return float(self._state[_CI])

    @property
    def correction(self) -> float:
        """c of the last step (rad/s)."""
        return float(self._state[_CC])

    def step(self, target: Pair, speed: Pair) -> float:
        """The correction c (rad/s) for this step; 0 when the coupler is switched off."""
        return self.correct(sync_error(target, speed))

    def correct(self, error: float) -> float:
        """``step`` for a sync error ε (rad/s) already computed."""
        return _couple(self._state, self._gains, float(error))


# --- both sides together ------------------------------------------------------------------------


_SIDES = ("left", "right")
CYCLE_OUTPUTS = ("reference_l", "reference_r", "command_l", "command_r", "sync_error",
                 "correction", "disturbance_l", "disturbance_r")  # what LowerLayer.cycle returns


class LowerLayer:
    """The lower layer of the two-layer loop: both sides and the cross-coupler, one step per dt.

    ``step`` returns the torque commands; what a test engineer records (sync error, correction,
    corrected speed references, commands; ``disturbance_estimate``) is left in attributes after
    each step. ``step`` is the two stages ``speed_references`` (cross-coupling, where the speed
    loop's reference is formed) and ``torque_commands`` (the per-side trackers), public so that a
    delay on one side's reference path can be put between them. ``cycle`` is ``step`` returning
    all of it at once (CYCLE_OUTPUTS), the loop's hot path.

    In torque mode the road load and J_equ per side come from ``set_road_load`` (call it every
    upper-layer step). The correction is then 0: Eq. 51 corrects a speed loop and torque mode has
    none; the sync error is still computed for the record.
    """

    def __init__(self, config: LowerLayerConfig | None = None) -> None:
        self.config = config if config is not None else LowerLayerConfig()
        cfg = self.config
        self._speed_mode = cfg.mode == "speed"
        self._trackers = (
            SpeedTracker(cfg.tracking, cfg.bench, cfg.dt),
            SpeedTracker(cfg.tracking, cfg.bench, cfg.dt),
        )
        self._torque_controllers = (
            TorqueModeController(cfg.torque_mode, cfg.bench, cfg.dt),
            TorqueModeController(cfg.torque_mode, cfg.bench, cfg.dt),
        )
        self._coupler = CrossCoupler(cfg.cross_coupling, cfg.dt)
        # One array of state (rows: the last step's outputs, left tracker, right tracker,
        # coupler) and one of gains (tracker, coupler): the controllers' own arrays become
        # views of their rows, so that one compiled call takes everything in two arguments.
        left, right = self._trackers
        coupler = self._coupler
        self._state = np.zeros((4, max(len(CYCLE_OUTPUTS), _TRACKER_STATE)))
        self._gains = np.zeros((2, left._gains.size))
        self._gains[0] = left._gains
        self._gains[1, : coupler._gains.size] = coupler._gains
        left._state = self._state[1, :_TRACKER_STATE]
        right._state = self._state[2, :_TRACKER_STATE]
        left._gains = right._gains = self._gains[0]
        coupler._state, coupler._gains = self._state[3, :2], self._gains[1, : coupler._gains.size]
        self._out = self._state[0]
        self.reset()

    def reset(self) -> None:
        """Every controller back to its initial state; the road load is forgotten."""
        for controller in self._trackers + self._torque_controllers:
            controller.reset()
        self._coupler.reset()
        self._road_load: Pair | None = None
        self._equivalent_inertia: Pair | None = None
        self._out[:] = 0.0

    @property
    def sync_error(self) -> float:
        """ε of the last step (rad/s)."""
        return float(self._out[4])

    @property
    def correction(self) -> float:
        """c of the last step (rad/s)."""
        return float(self._out[5])

    @property
    def speed_reference(self) -> Pair:
        """ω* ∓ c given to the trackers in the last step (rad/s)."""
        return Pair(*self._out[0:2].tolist())

    @property
    def torque_command(self) -> Pair:
        """The last step's commands (N·m)."""
        return Pair(*self._out[2:4].tolist())

    @property
    def disturbance_estimate(self) -> Pair:
        """d̂ per side (N·m) of the speed trackers' observers."""
        left, right = self._trackers
        return Pair(left.disturbance_estimate, right.disturbance_estimate)

    def set_road_load(self, road_load_torque: Pair, equivalent_inertia: Pair) -> None:
        """Torque mode: the road load T_l (N·m) and J_equ (kg·m²) per side for the next steps."""
        # once per upper-layer step, not per period: the edge where the upper layer's values enter
        self._road_load = Pair(*(finite(f"road_load_torque.{side}", value)
                                 for side, value in zip(_SIDES, road_load_torque, strict=True)))
        self._equivalent_inertia = Pair(*(
            in_range(f"equivalent_inertia.{side}", value, 0.0, low_open=True)
            for side, value in zip(_SIDES, equivalent_inertia, strict=True)))  # fmt: skip

    def step(self, target: Pair, measured_speed: Pair, measured_torque: Pair) -> Pair:
        """Torque commands (N·m, positive brakes) from ω*(n+1), ω(n) and T_e(n) per side."""
        reference = self.speed_references(target, measured_speed)
        return self.torque_commands(reference, measured_speed, measured_torque)

    def cycle(self, target: Pair, measured_speed: Pair, measured_torque: Pair) -> tuple:
        """``step``, returning the CYCLE_OUTPUTS (floats) of this step in one tuple."""
        if not self._speed_mode:
            self.step(target, measured_speed, measured_torque)
            return tuple(self._out.tolist())
        # numba converts the arguments (an int compiles its own version once)
        out = _cycle(self._state, self._gains, *target, *measured_speed, *measured_torque)
        if out is None:
            _raise_non_finite(target=target, measured_speed=measured_speed,
                              measured_torque=measured_torque)
        return out

    def speed_references(self, target: Pair, measured_speed: Pair) -> Pair:
        """Stage 1: sync error and cross-coupling; returns ω_ref = (ω_l* − c, ω_r* + c)."""
        target_l, target_r = target
        speed_l, speed_r = measured_speed
        if not math.isfinite(target_l + target_r + speed_l + speed_r):
            _raise_non_finite(target=target, measured_speed=measured_speed)
        out, coupler = self._out, self._coupler
        _references(out, coupler._state, coupler._gains, self._speed_mode, float(target_l),
                    float(target_r), float(speed_l), float(speed_r))
        return tuple_new(Pair, (float(out[0]), float(out[1])))

    def torque_commands(self, reference: Pair, measured_speed: Pair, measured_torque: Pair) -> Pair:
        """Stage 2: each side's command from its speed reference (speed mode) or from Eq. 9
        with the road load of ``set_road_load`` (torque mode; the reference is not used)."""
        reference_l, reference_r = reference
        speed_l, speed_r = measured_speed
        torque_l, torque_r = measured_torque
        if not math.isfinite(reference_l + reference_r + speed_l + speed_r + torque_l + torque_r):
            _raise_non_finite(
                reference=reference, measured_speed=measured_speed, measured_torque=measured_torque
            )
        out = self._out
        if self._speed_mode:
            left, right = self._trackers
            _commands(out, left._state, right._state, left._gains, float(reference_l),
                      float(reference_r), float(speed_l), float(speed_r), float(torque_l),
                      float(torque_r))  # fmt: skip
        else:
            if self._road_load is None or self._equivalent_inertia is None:
                raise RuntimeError("torque mode: call set_road_load() before step()")
            left, right = self._torque_controllers
            load, inertia = self._road_load, self._equivalent_inertia
            out[2] = left.step(load[0], inertia[0], speed_l)
            out[3] = right.step(load[1], inertia[1], speed_r)
        return tuple_new(Pair, (float(out[2]), float(out[3])))


def _raise_non_finite(**pairs: Pair) -> None:
    """ValueError naming the input that holds a NaN or an infinity. The callers test the sum of
    all values with one isfinite (cheap, every step) and only then come here."""
    for name, pair in pairs.items():
        if not (math.isfinite(pair[0]) and math.isfinite(pair[1])):
            raise ValueError(f"{name}: must be finite, got {tuple(pair)!r}")
    raise ValueError(f"inputs too large to add up: {pairs!r}")
