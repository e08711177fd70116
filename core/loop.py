"""The two-layer loop (paper §5, Figure 8): one test profile run against one bench.

Every lower-layer period (1 kHz by default) the loop waits for its deadline on the clock, reads
the bench, checks the safety limits, runs the lower layer (cross-coupling, then per-side speed
tracking) and writes the load-motor torque commands. Every ``lower_steps_per_upper`` periods
(100 Hz by default) it first runs the upper layer, which turns the sample and the profile's
terrain into the next target sprocket speeds. Both the clock and the bench are passed in, so the
same loop runs in virtual time against the emulated bench and in real time against CAN drives.

A profile's command delay is applied here, on the delayed side's speed-reference path between
the two lower-layer stages: the side then tracks its target that much later (paper Figure 10B).
Torque pulses and sensor biases belong to the bench (the emulator injects them), adhesion to
the terrain the upper layer sees.

Every period records one row, its values in ``TRACE_COLUMNS`` order (``CHANNEL_SPECS`` describes
each); rows are handed out in blocks (``on_block``) while the run goes on and kept for the result
unless ``keep_trace=False``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core.bench_interface import Bench, BenchSample, Clock
from core.control import (
    CYCLE_OUTPUTS,
    BenchModel,
    CrossCouplingGains,
    LowerLayer,
    LowerLayerConfig,
    SpeedTrackingGains,
)
from core.lower_periods import LowerPeriods, PeriodRunner, lower_period
from core.pair import Pair, tuple_new
from core.profiles import MAX_DELAY_SAMPLES, CommandDelay, ProfileState, TestProfile
from core.safety import SafetyLimits, check_sample
from core.upper import FLAG_BAD_SAMPLE, FLAG_NO_STEADY_STATE, UpperConfig, UpperLayer

# The description of each recorded channel, (name, unit), in row order: first what changes every
# lower-layer period, then what the upper layer holds between its steps. Per-side channels end
# in _l / _r.
CHANNEL_SPECS: tuple[tuple[str, str], ...] = (
    ("time", "s"),
    ("speed_l", "rad/s"),  # measured sprocket speed
    ("speed_r", "rad/s"),
    ("torque_l", "N·m"),  # measured drive torque T_e (torque flange)
    ("torque_r", "N·m"),
    ("steering_angle", "rad"),  # measured steering-wheel angle
    ("reference_l", "rad/s"),  # speed reference after cross-coupling (and any delay)
    ("reference_r", "rad/s"),
    ("command_l", "N·m"),  # load-motor torque command, positive brakes
    ("command_r", "N·m"),
    ("sync_error", "rad/s"),  # (ω_l − ω_l*) − (ω_r − ω_r*)
    ("correction", "rad/s"),  # cross-coupling output c (Eq. 51)
    ("disturbance_l", "N·m"),  # disturbance observer estimate d̂
    ("disturbance_r", "N·m"),
    # held between upper-layer steps
    ("target_speed_l", "rad/s"),  # ω*, the upper layer's target (Eq. 7)
    ("target_speed_r", "rad/s"),
    ("road_load_l", "N·m"),  # T_l per side (Eq. 6)
    ("road_load_r", "N·m"),
    ("inertia_l", "kg·m²"),  # J_equ per side (Eqs. 41/43/48)
    ("inertia_r", "kg·m²"),
    ("vehicle_speed", "m/s"),  # the virtual vehicle's speed
    ("profile_speed", "m/s"),  # the profile's target vehicle speed
    ("curvature", "1/m"),
    ("yaw_rate", "rad/s"),
    ("heading", "rad"),  # heading against the slope's fall line
    ("slope", "rad"),
    ("slip_l", "1"),
    ("slip_r", "1"),
    ("normal_load_l", "N"),
    ("normal_load_r", "N"),
    ("transfer_force", "N"),  # F_drag between the sides (Eq. 45)
    ("delay_l", "s"),  # reference-path delay in force
    ("delay_r", "s"),
    ("flags", "bits"),  # FLAG_BITS
    # the environmental chamber, read every chamber poll (NaN: no chamber), ENVIRONMENT_CHANNELS
    ("chamber_temperature", "°C"),  # the chamber's air
    ("chamber_humidity", "%"),  # relative humidity
    ("chamber_temperature_setpoint", "°C"),
    ("chamber_humidity_setpoint", "%"),
    ("chamber_state", "1"),  # CHAMBER_STATE_CODES
)
# the order of the values in a recorded row, "time" first (the keys of a TraceArrays alike)
TRACE_COLUMNS = tuple(name for name, _ in CHANNEL_SPECS)
# a row is (time, speeds, torques, steering angle, LowerLayer.cycle's outputs, the upper step's)
assert TRACE_COLUMNS[6 : 6 + len(CYCLE_OUTPUTS)] == CYCLE_OUTPUTS
CHANNEL_UNITS = dict(CHANNEL_SPECS)  # name -> unit
FLAG_BITS = {FLAG_BAD_SAMPLE: 1, FLAG_NO_STEADY_STATE: 2}
ENVIRONMENT_CHANNELS = TRACE_COLUMNS[-5:]
NO_ENVIRONMENT = (math.nan,) * len(ENVIRONMENT_CHANNELS)
# chamber_state's values: the chamber's state as a number (an unknown state is NaN)
CHAMBER_STATE_CODES = {"stopped": 0.0, "running": 1.0, "alarm": 2.0, "fault": 3.0}
Environment = Callable[[float], tuple[float, ...]]
"""Called every upper step with the run time: the ENVIRONMENT_CHANNELS values (held)."""

TraceArrays = dict[str, np.ndarray]  # a recorded run: one float array per column
StopRequest = Callable[[], str | None]
"""Polled every upper step: None to go on, or why to stop ("abort: ..." or "estop: ...": the run
ends aborted; "fault: ...": it ends failed)."""


@dataclass(frozen=True)
class LoopEvent:
    """Something that happened in a run, on the loop's clock (not the storage's Event row)."""

    time: float  # s, on the loop's clock
    kind: str  # "start", "end", "limit_trip", "fault", "abort", "estop", "upper_flag"
    message: str


@dataclass
class LoopResult:
    status: str  # "completed", "aborted" or "failed"
    end_time: float  # s, the last recorded period
    events: list[LoopEvent] = field(default_factory=list)
    trace: TraceArrays | None = None  # None when keep_trace=False


def lower_layer_config(
    profile: TestProfile, cross_coupling: bool | None = None
) -> LowerLayerConfig:
    """The lower layer as the profile's control options configure it."""
    control = profile.control
    enabled = control.cross_coupling if cross_coupling is None else cross_coupling
    return LowerLayerConfig(
        dt=control.lower_period,
        mode=control.mode,
        bench=BenchModel(inertia=control.bench_inertia, max_torque=control.max_torque),
        tracking=SpeedTrackingGains(
            reach_time=control.tracking_reach_time,
            kp=control.tracking_kp,
            ki=control.tracking_ki,
            dob_cutoff_hz=control.dob_cutoff_hz,
        ),
        cross_coupling=CrossCouplingGains(enabled=enabled, kp=control.ccc_kp, ki=control.ccc_ki),
    )


def upper_config(profile: TestProfile) -> UpperConfig:
    inertia = profile.control.bench_inertia
    return UpperConfig(
        vehicle=profile.vehicle.to_params(),
        soil=profile.soil.to_params(),
        steering=profile.steering.to_map(),
        dt=profile.control.upper_period,
        bench_inertia=Pair(inertia, inertia),
    )


class _DelayLine:
    """The last MAX_DELAY_SAMPLES speed references of one side, to hand one out late."""

    def __init__(self) -> None:
        self._buffer = [math.nan] * (MAX_DELAY_SAMPLES + 1)
        self._index = 0

    def push(self, value: float, delay_steps: int) -> float:
        size = len(self._buffer)
        self._index = (self._index + 1) % size
        self._buffer[self._index] = value
        if delay_steps <= 0:
            return value
        late = self._buffer[(self._index - delay_steps) % size]
        return value if math.isnan(late) else late  # before the buffer fills: no older value


class _HeadingTracker:
    """θ(t) = heading + ψ(t) − ψ(heading_since) on follow-yaw segments, else the fixed heading
    (see ProfileState); ψ(heading_since) is the yaw when the loop first sees that start time."""

    def __init__(self) -> None:
        self._since = math.nan
        self._yaw_at_since = 0.0

    def heading(self, state: ProfileState, yaw_angle: float) -> float:
        """The terrain's heading θ at this step."""
        heading = state.heading
        if state.heading_mode == "follow-yaw":
            if state.heading_since != self._since:
                self._since, self._yaw_at_since = state.heading_since, yaw_angle
            heading += yaw_angle - self._yaw_at_since
        return heading


def run_loop(
    profile: TestProfile,
    bench: Bench,
    clock: Clock,
    *,
    cross_coupling: bool | None = None,
    lower_config: LowerLayerConfig | None = None,
    safety: SafetyLimits | None = None,
    stop_request: StopRequest | None = None,
    on_block: Callable[[list[tuple]], None] | None = None,
    block_steps: int = 100,
    on_event: Callable[[LoopEvent], None] | None = None,
    progress: Callable[[float], None] | None = None,
    keep_trace: bool = True,
    on_start: Callable[[], None] | None = None,
    environment: Environment | None = None,
    compiled_upper: bool = True,
    compiled_periods: bool = True,
) -> LoopResult:
    """Run ``profile`` on ``bench`` from clock time 0 to the profile's duration.

    ``cross_coupling`` overrides the profile's switch; ``lower_config`` replaces the lower layer
    the profile configures (for experiments on the controllers). Rows (tuples in TRACE_COLUMNS
    order) reach ``on_block`` every ``block_steps`` periods and at the end; events reach
    ``on_event`` as they happen; ``progress`` gets the simulated time once per upper step;
    ``on_start`` is called once just before the first wait (a real-time clock's run starts
    there, so the loop's own set-up is not counted as lateness). ``environment`` gives the
    chamber channels at each upper step (None: NaN, no chamber). ``compiled_upper=False`` runs
    the upper layer's Python path only (the reference its compiled step is tested against).
    A bench that offers a compiled run of lower-layer periods on this clock (``period_runner``,
    core.lower_periods: the emulated bench in virtual time) runs the periods between two upper
    steps in one call; ``compiled_periods=False`` runs every period through read() and write()
    instead, as on any other bench (the reference the compiled periods are tested against).
    Any safety trip, bench fault or stop request stops the bench (torque ramps to zero) and
    ends the run with an event; the data up to that moment is kept. An exception inside the
    loop also stops the bench first.
    """
    lower = lower_config or lower_layer_config(profile, cross_coupling)
    run = _Run(profile, bench, clock, lower, safety or SafetyLimits(), on_event, environment,
               compiled_upper)
    rows: list[tuple] = []
    block: list[tuple] = []
    runner = _period_runner(bench, clock, lower) if compiled_periods else None
    table = None
    try:
        if runner is None:
            status = run.execute(stop_request, progress, _recorder(rows, block, on_block,
                                                                    block_steps, keep_trace),
                                 on_start)
        else:
            table = _Table(profile, keep_trace, block, on_block, block_steps)
            status = run.execute_compiled(runner, table, stop_request, progress, on_start)
    except Exception as exc:
        bench.stop()
        run.emit("fault", f"loop error: {type(exc).__name__}: {exc}")
        raise
    finally:
        if on_block is not None and block:
            on_block(list(block))
    result = LoopResult(status, run.last_time, run.events)
    if keep_trace:
        result.trace = rows_to_trace(rows) if table is None else table.trace()
    return result


def _period_runner(bench: Bench, clock: Clock, lower: LowerLayerConfig) -> PeriodRunner | None:
    """The bench's compiled run of lower-layer periods on this clock, if it has one and the
    lower layer is the speed-tracking one it runs."""
    offer = getattr(bench, "period_runner", None)
    if offer is None or lower.mode != "speed":
        return None
    return offer(clock)


class _Table:
    """The trace as one preallocated float table (the compiled periods write into it): every
    period's row when the trace is kept, else the current upper step's only; rows reach
    ``on_block`` as tuples in blocks of exactly ``block_steps``, as ``_recorder`` hands them."""

    def __init__(self, profile: TestProfile, keep_trace: bool, block: list[tuple],
                 on_block: Callable[[list[tuple]], None] | None, block_steps: int) -> None:
        control = profile.control
        steps = round(profile.duration / control.lower_period)
        size = steps if keep_trace else control.lower_steps_per_upper
        # column-major: the trace's channels are its columns, each copied out in one piece
        self.rows = np.full((size, len(TRACE_COLUMNS)), math.nan, order="F")
        self.keep = keep_trace
        self.recorded = 0  # periods with a complete row
        self._block, self._on_block, self._block_steps = block, on_block, block_steps

    def first_row(self, k: int) -> int:
        """The period that row 0 holds from upper step k on."""
        return 0 if self.keep else k

    def recorded_to(self, k: int, row0: int) -> None:
        """Periods up to k − 1 are complete: hand the new rows out."""
        if self._on_block is not None:
            new = self.rows[self.recorded - row0:k - row0].tolist()
            self._block.extend(map(tuple, new))
            while len(self._block) >= self._block_steps:
                self._on_block(self._block[:self._block_steps])
                del self._block[:self._block_steps]
        self.recorded = k

    def trace(self) -> TraceArrays:
        """The recorded rows, one array per column: views of the table (column-major, so each
        is contiguous), not copies: copying 39 columns of a 60 s run cost ~3 % of its CPU, and
        nothing writes into the table after the run."""
        table = self.rows[:self.recorded]
        return {name: table[:, i] for i, name in enumerate(TRACE_COLUMNS)}


def _recorder(rows, block, on_block, block_steps, keep_trace) -> Callable[[tuple], None]:
    if on_block is None:  # headless: a bound append, no Python frame per period
        return rows.append if keep_trace else _discard

    def record(row: tuple) -> None:
        if keep_trace:
            rows.append(row)
        if on_block is not None:
            block.append(row)
            if len(block) >= block_steps:
                on_block(list(block))
                block.clear()

    return record


def _discard(row: tuple) -> None:
    pass


def rows_to_trace(rows: list[tuple]) -> TraceArrays:
    """Recorded rows as one float array per channel."""
    table = np.array(rows, dtype=float).reshape(-1, len(TRACE_COLUMNS))
    return {name: table[:, i].copy() for i, name in enumerate(TRACE_COLUMNS)}


class _Run:
    """The state of one run; ``execute`` is the loop itself."""

    def __init__(self, profile, bench, clock, lower_config, safety, on_event,
                 environment=None, compiled=True) -> None:
        self.profile, self.bench, self.clock, self.safety = profile, bench, clock, safety
        self.environment = environment
        self.on_event = on_event
        self.events: list[LoopEvent] = []
        self.last_time = 0.0
        r = profile.vehicle.sprocket_radius
        start = profile.initial_speed / r
        self.upper = UpperLayer(upper_config(profile), Pair(start, start), compiled=compiled)
        self.lower = LowerLayer(lower_config)
        self.delays = (_DelayLine(), _DelayLine())
        self.heading = _HeadingTracker()
        self.yaw_angle = 0.0
        self.flags_seen: set[str] = set()
        control = profile.control  # its periods are properties: computed once, here
        self.per_upper = control.lower_steps_per_upper
        self.lower_period, self.upper_period = control.lower_period, control.upper_period
        self.duration, self.torque_mode = profile.duration, control.mode == "torque"
        self._disturbances = self._delay = None  # the last disturbance state and its delays

    def emit(self, kind: str, message: str) -> None:
        event = LoopEvent(self.last_time, kind, message)
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def execute(self, stop_request, progress, record, on_start=None) -> str:
        profile, lower = self.profile, self.lower
        control = profile.control
        dt, per_upper = control.lower_period, control.lower_steps_per_upper
        steps = round(profile.duration / dt)
        ccc = "on" if lower.config.cross_coupling.enabled else "off"
        self.emit("start", f"{profile.name}: {profile.duration:g} s, cross-coupling {ccc}")
        # the hot path: one pass per lower-layer period, names bound once
        wait, read, write = self.clock.wait_until, self.bench.read, self.bench.write
        references, commands, cycle = (
            lower.speed_references, lower.torque_commands, lower.cycle)
        delayed = any(isinstance(d, CommandDelay) for d in profile.disturbances)
        delay_l, delay_r = (line.push for line in self.delays)
        safety = self.safety
        target = held = None
        steps_l = steps_r = 0
        out: tuple = (0.0,) * len(CYCLE_OUTPUTS)
        if on_start is not None:
            on_start()
        for k in range(steps):
            t = k * dt
            wait(t)
            sample = read()
            self.last_time = t
            trip = check_sample(sample, safety, out[4], t)  # the last step's sync error
            if trip:
                return self._end("failed", *trip)
            if k % per_upper == 0:
                if stop_request is not None and (reason := stop_request()):
                    return self._end(*_stop_kind(reason))
                target, held, (steps_l, steps_r) = self._upper_step(sample, t)
                if progress is not None:
                    progress(t)
            speed, torque = sample.sprocket_speed, sample.sprocket_torque
            if delayed:  # the delay sits between the two stages, on the reference path
                reference = references(target, speed)
                reference = Pair(delay_l(reference[0], steps_l), delay_r(reference[1], steps_r))
                commands(reference, speed, torque)
                # the references as recorded: the delayed ones the trackers were given
                out = (*reference, *lower.torque_command, lower.sync_error, lower.correction,
                       *lower.disturbance_estimate)  # fmt: skip
            else:
                out = cycle(target, speed, torque)  # CYCLE_OUTPUTS
            write(tuple_new(Pair, out[2:4]))
            record((t, speed[0], speed[1], torque[0], torque[1], sample.steering_angle, *out,
                    *held))  # fmt: skip
        return self._end("completed", "end", f"completed at {self.last_time:.3f} s")

    def execute_compiled(self, runner: PeriodRunner, table: _Table, stop_request, progress,
                         on_start=None) -> str:
        """``execute`` with the bench's compiled periods: each upper step in Python on its
        period's sample (the one the runner read at the end of its last call, else read and
        checked here), then that period and the ones up to the next upper step through
        ``runner``, and in Python again any it hands back."""
        profile, control = self.profile, self.profile.control
        dt, per_upper = control.lower_period, control.lower_steps_per_upper
        steps = round(profile.duration / dt)
        ccc = "on" if self.lower.config.cross_coupling.enabled else "off"
        self.emit("start", f"{profile.name}: {profile.duration:g} s, cross-coupling {ccc}")
        delayed = any(isinstance(d, CommandDelay) for d in profile.disturbances)
        periods = LowerPeriods.create(dt, self.lower._state, self.lower._gains, self.safety,
                                      delayed, table.rows)
        if on_start is not None:
            on_start()
        for k0 in range(0, steps, per_upper):
            end = min(k0 + per_upper, steps)
            row0 = table.first_row(k0)
            periods.start_rows(row0)
            k = k0
            try:
                status = self._upper_period(periods, k0, stop_request, progress)
                if status is not None:
                    return status
                while k < end:
                    done = runner(periods, k, end - k, end < steps)  # and the next step's read
                    if done:
                        k += done
                        self.last_time = (k - 1) * dt
                    if k < end:  # handed back: this period in Python
                        status = self._python_period(periods, k)
                        if status is not None:
                            return status
                        k += 1
            finally:  # also on the way out: the rows so far, as the per-period path has them
                table.recorded_to(k, row0)
        return self._end("completed", "end", f"completed at {self.last_time:.3f} s")

    def _read(self, periods: LowerPeriods, k: int, store: bool = False) -> BenchSample | str:
        """Period k's sample: the stored one if it was read already (checked then), else read
        from the bench, checked and, with ``store``, stored for the runner; or the run's status
        if it ends here."""
        t = k * periods.dt
        self.last_time = t
        sample = periods.read_sample(k)
        if sample is not None:
            return sample
        self.clock.wait_until(t)
        sample = self.bench.read()
        trip = check_sample(sample, self.safety, periods.sync_error, t)
        if trip:
            return self._end("failed", *trip)
        if store:
            periods.store_sample(k, sample)
        return sample

    def _upper_period(self, periods: LowerPeriods, k: int, stop_request,
                      progress) -> str | None:
        """The Python part of an upper step's period k (its sample, the stop request, the upper
        step); the sample stays stored for the period's lower layer. The run's status if it
        ends here."""
        sample = self._read(periods, k, store=True)
        if isinstance(sample, str):
            return sample
        if stop_request is not None and (reason := stop_request()):
            return self._end(*_stop_kind(reason))
        t = self.last_time
        target, held, delay_steps = self._upper_step(sample, t)
        if not math.isfinite(target[0] + target[1]):  # raises the lower layer's ValueError
            self.lower.cycle(target, sample.sprocket_speed, sample.sprocket_torque)
        periods.hold(target, delay_steps, held)
        if progress is not None:
            progress(t)
        return None

    def _python_period(self, periods: LowerPeriods, k: int) -> str | None:
        """Period k's lower layer and write in Python (one the runner handed back); the run's
        status if it ends here."""
        sample = self._read(periods, k)
        if isinstance(sample, str):
            return sample
        (speed_l, speed_r), (torque_l, torque_r) = sample.sprocket_speed, sample.sprocket_torque
        if not lower_period(periods.control_state, periods.control_gains, periods.variables,
                            periods.delay_lines, periods.rows, k, self.last_time, speed_l,
                            speed_r, torque_l, torque_r, sample.steering_angle):
            raise RuntimeError("the compiled safety check disagrees with check_sample")
        self.bench.write(tuple_new(Pair, periods.commands))
        return None

    def _upper_step(self, sample: BenchSample, t: float) -> tuple[Pair, tuple, tuple]:
        """One upper-layer step: (targets, the channels it holds, delay in periods per side)."""
        state = self.profile.state_at(min(t, self.duration))
        delay_steps, delays = self._delays(t)
        # the output's numbers (core.upper.VALUE_FIELDS): no UpperOutput on a compiled step
        heading = self.heading.heading(state, self.yaw_angle)
        out, out_flags = self.upper.step_values(sample, state.slope, heading, state.adhesion)
        self.yaw_angle += out[11] * self.upper_period  # yaw_rate
        if self.torque_mode:
            self.lower.set_road_load(tuple_new(Pair, out[2:4]), tuple_new(Pair, out[4:6]))
        flags = 0
        for flag in out_flags:
            flags |= FLAG_BITS.get(flag, 0)
            if flag not in self.flags_seen:
                self.flags_seen.add(flag)
                self.emit("upper_flag", f"upper layer: {flag} first at {t:.3f} s")
        # targets, road loads, inertias, speed, the profile's, curvature, yaw rate, heading
        held = (
            *out[0:6], out[10], state.speed, out[12], out[11], out[13], state.slope, *out[14:18],
            out[8], *delays, flags,
            *(NO_ENVIRONMENT if self.environment is None else self.environment(t)),
        )  # fmt: skip
        return tuple_new(Pair, out[0:2]), held, delay_steps

    def _delays(self, t: float) -> tuple[tuple[int, int], tuple[float, float]]:
        """The profile's command delay at t per side: in periods, and as recorded (s). Worked
        out again only when the disturbance state changes (the schedule hands out one frozen
        object between two of its edges)."""
        disturbances = self.profile.disturbances_at(t)
        if disturbances is not self._disturbances:
            dt, delay = self.lower_period, disturbances.delay
            steps = (round(delay[0] / dt), round(delay[1] / dt))
            self._disturbances, self._delay = disturbances, (steps, (steps[0] * dt, steps[1] * dt))
        return self._delay

    def _end(self, status: str, kind: str, message: str) -> str:
        self.bench.stop()
        self.emit(kind, message)
        if kind != "end":
            self.emit("end", f"{status} at {self.last_time:.3f} s")
        return status


def _stop_kind(reason: str) -> tuple[str, str, str]:
    if reason.startswith("fault"):  # the worker's own reason (its memory cap): a failure
        return "failed", "fault", reason
    kind = "estop" if reason.startswith("estop") else "abort"
    return "aborted", kind, reason
