"""Mirror mode's ruckig follower (services/actuator/mirror.py) with the actuator's one safety guard
behind it, cycle by cycle on a simulated clock (no threads, no bus): a step, the limits, a moving
stream's lag, a hold and the resume after it, and the old linear follower still there."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bench.mirror_latency import lag_s
from services.actuator import mirror
from services.actuator.mirror import MirrorFollower
from services.shelf.kalman import FilterConfig, JointFilter
from twin import robot_config
from twin.setpoint_guard import SetpointGuard

CFG = robot_config.load()
DT = CFG.cycle_s
N = len(CFG.joints)
MID, HALF = (CFG.lo + CFG.hi) / 2, (CFG.hi - CFG.lo) / 2   # each joint's range
SAMPLE_S = 0.005      # the twin republishes the shelf's 200 Hz
RX_DELAY_S = 0.001    # a sample's way from the twin to the actuator


class Loop:
    """ActuatorCore's mirror path, minus the threads: accept the samples due, desired -> guard."""

    def __init__(self, kind: str = "ruckig", start: np.ndarray | None = None):
        self.f = MirrorFollower(DT, CFG, kind=kind)
        self.g = SetpointGuard(CFG, np.zeros(N) if start is None else start)
        self.t = 0.0
        self.desired: list[np.ndarray] = []   # what the follower asked, cycle by cycle
        self.sent: list[np.ndarray] = []      # what the guard let out
        self.stamps: list[float] = []

    def cycle(self, samples=()) -> np.ndarray:
        for when, target in samples:
            self.f.accept(target, when)
        d = self.f.desired(self.t, self.g.pos)
        sp = self.g.brake() if d is None else self.g.step(d)   # ActuatorCore._cycle's choice
        self.desired.append(sp if d is None else d)
        self.sent.append(sp)
        self.stamps.append(self.t)
        self.t += DT
        return sp

    def brake(self) -> np.ndarray:
        """A held cycle (ActuatorCore: desired None -> SetpointGuard.brake)."""
        sp = self.g.brake()
        self.sent.append(sp)
        self.stamps.append(self.t)
        self.t += DT
        return sp

    def run(self, stream, until: float) -> None:
        """stream(t) -> {joint: rad}, sampled every SAMPLE_S, each arriving RX_DELAY_S later."""
        next_s = getattr(self, "_next_s", self.t)
        while self.t < until:
            due = []
            while next_s + RX_DELAY_S <= self.t:
                due.append((next_s + RX_DELAY_S, stream(next_s)))
                next_s += SAMPLE_S
            self.cycle(due)
        self._next_s = next_s


def finite_differences(points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    x = np.array(points)
    v = np.diff(x, axis=0) / DT
    return v, np.diff(v, axis=0) / DT


def test_follower_chosen_by_environment(monkeypatch):
    monkeypatch.delenv(mirror.FOLLOWER_ENV, raising=False)
    assert MirrorFollower(DT).kind == "ruckig"
    monkeypatch.setenv(mirror.FOLLOWER_ENV, "linear")
    assert MirrorFollower(DT).kind == "linear"
    monkeypatch.setenv(mirror.FOLLOWER_ENV, "spline")
    with pytest.raises(ValueError, match="TSC_MIRROR_FOLLOWER"):
        MirrorFollower(DT)


def test_step_reached_within_the_time_ruckig_predicts():
    """A sample 5 deg away, held there: the set-point lands on it, at rest, when ruckig said."""
    goal = math.radians(5.0)
    loop = Loop()
    loop.cycle()                                     # first cycle: the follower brakes, learns where it is
    loop.cycle([(loop.t, {0: goal})])                # the sample: ruckig plans from the set-point
    predicted = loop.f.planned_s[0]
    start = loop.stamps[-1] - DT                     # this cycle's set-point is the trajectory at DT
    # bang-bang at 500 deg/s^2 over 5 deg: 2 sqrt(d/a) = 0.2 s (the 60 deg/s limit is not reached)
    assert predicted == pytest.approx(2 * math.sqrt(goal / CFG.amax[0] / mirror.LIMIT_MARGIN), rel=0.02)
    while loop.t < start + 2 * predicted:
        loop.cycle([(loop.t, {0: goal})])
    sent = np.array(loop.sent)[:, 0]
    there = np.flatnonzero(np.abs(sent - goal) < 1e-9)
    assert len(there) and np.all(np.abs(sent[there[0]:] - goal) < 1e-9)   # got there, and stays
    reached = loop.stamps[there[0]] - start
    assert predicted - 1e-9 <= reached < predicted + DT, (reached, predicted)   # the first cycle at or after
    assert np.allclose(np.array(loop.sent)[:, 1:], 0.0)   # the joints not sampled stay put
    assert loop.g.limited == 0 and loop.f.guard_bound == 0


def test_set_points_within_the_limits_on_a_stream_that_asks_more():
    """Steps, fast sines, vibration and noise far beyond the drives, inside the joints' ranges
    (near a limit the guard brakes earlier than ruckig, in whole cycles, and may cut it there):
    every set-point ruckig asks is one the guard passes unchanged (finite differences within the
    velocity and acceleration limits)."""
    rng = np.random.default_rng(3)
    steps = MID + HALF * rng.uniform(-0.5, 0.5, size=(40, N))

    def stream(t: float) -> dict[int, float]:
        base = steps[int(t / 0.25) % len(steps)]
        wave = (0.3 * HALF * np.sin(2 * np.pi * 3.0 * t + np.arange(N))
                + math.radians(0.3) * np.sin(2 * np.pi * 11.0 * t))
        return dict(enumerate(base + wave + rng.normal(0.0, math.radians(0.5), N)))

    loop = Loop()
    loop.run(stream, 6.0)
    v, a = finite_differences(loop.desired)
    assert np.all(np.abs(v) <= CFG.vmax * (1 + 1e-9)), np.degrees(np.abs(v).max())
    assert np.all(np.abs(a) <= CFG.amax * (1 + 1e-6)), np.degrees(np.abs(a).max())
    # ... hard against them, so the limits are what was tested
    assert np.abs(v).max() > 0.9 * CFG.vmax.max() and np.abs(a).max() > 0.9 * CFG.amax.max()
    assert loop.g.limited == 0 and loop.f.guard_bound == 0 and loop.f.ruckig_errors == 0
    assert np.allclose(loop.desired[1:], loop.sent[1:], atol=1e-12)


def demonstrator(t: float) -> np.ndarray:
    """Slow arm motion, within the drives' limits, in every joint's range."""
    amp = np.minimum(math.radians(8.0), 0.5 * HALF)   # at most 44 deg/s and 260 deg/s^2
    return MID + amp * (np.sin(2 * np.pi * 0.5 * t + np.arange(N)) + 0.25 * np.sin(2 * np.pi * 1.5 * t))


def shelf_stream(seed: int):
    """The demonstrator as the twin passes the shelf on: the potentiometers' noise (0.5 deg) and the
    frame's vibration (0.3 deg at 8-14 Hz), as emulators/shelf.py makes them, through the shelf's
    own Kalman filter (services/shelf/kalman.py) -> (stream(t), the samples it gave)."""
    rng = np.random.default_rng(seed)
    kf = JointFilter(N, FilterConfig())
    vib_hz, phase = rng.uniform(8.0, 14.0, N), rng.uniform(0.0, 2 * np.pi, N)
    samples: list[tuple[float, np.ndarray]] = []

    def stream(t: float) -> dict[int, float]:
        raw = (demonstrator(t) + rng.normal(0.0, math.radians(0.5), N)
               + math.radians(0.3) * np.sin(2 * np.pi * vib_hz * t + phase))
        x, _ = kf.step(SAMPLE_S, raw, np.ones(N, dtype=bool))
        samples.append((t, x))
        return dict(enumerate(x))
    return stream, samples


def test_tracks_a_moving_stream_with_little_lag():
    """The lag bench.mirror_latency's measure finds from the samples to the set-points: measured
    10.3-12.0 ms (the six joints) for the ruckig follower, 19.6-24.4 ms for the linear one."""
    lags = {}
    for kind in ("ruckig", "linear"):
        stream, samples = shelf_stream(5)
        loop = Loop(kind, start=demonstrator(0.0))
        loop.run(stream, 8.0)
        t_s = np.array([s[0] for s in samples])
        x_s = np.array([s[1] for s in samples])
        sent = np.array(loop.sent)
        lags[kind] = [lag_s((t_s, x_s[:, j]), (np.array(loop.stamps), sent[:, j]), max_lag_s=0.1) for j in range(N)]
        if kind == "ruckig":
            assert loop.g.limited == 0 and loop.f.guard_bound == 0
    assert max(lags["ruckig"]) < 0.014, lags
    assert min(lags["linear"]) > max(lags["ruckig"]) + 0.005, lags


def test_a_slow_twin_goes_to_the_linear_follower(monkeypatch):
    """The sim's default 8 Hz: extrapolating from samples 125 ms apart over-reaches (10-13 deg with
    the ruckig path forced), so such a stream is interpolated as before, a sample late."""
    monkeypatch.setattr(__import__(__name__), "SAMPLE_S", 0.125)
    errors = {}
    for kind, slow_s in (("linear", mirror.SLOW_STREAM_S), ("ruckig", mirror.SLOW_STREAM_S), ("forced", 1.0)):
        monkeypatch.setattr(mirror, "SLOW_STREAM_S", slow_s)
        loop = Loop("linear" if kind == "linear" else "ruckig", start=demonstrator(0.0))
        loop.run(lambda t: dict(enumerate(demonstrator(t))), 6.0)
        truth = np.array([demonstrator(t) for t in loop.stamps])
        errors[kind] = float(np.abs(np.array(loop.sent) - truth)[250:].max())
    assert errors["ruckig"] == pytest.approx(errors["linear"]), errors
    assert errors["forced"] > 1.5 * errors["linear"], errors


def test_hold_then_resume():
    """Moving fast, the watchdog holds: the guard brakes, the follower forgets. Samples come back
    at another pose before the brake is done: ruckig takes over from the braking set-point (the
    guard never has to cut it) and gets there."""
    v = math.radians(50.0)
    loop = Loop()
    loop.run(lambda t: {2: v * t}, 0.6)              # a ramp at 50 deg/s (l_elbow_pitch: to 30 of 60 deg)
    assert abs(loop.sent[-1][2] - loop.sent[-2][2]) / DT == pytest.approx(v, rel=0.05)
    f = loop.f
    f.hold(loop.t, last_late=0.0, silent=True)
    assert (f.holds, len(f.hold_events), f.fresh) == (1, 1, False)
    for _ in range(5):                               # 5 held cycles: still moving, at 30 deg/s
        loop.brake()
    assert abs(loop.sent[-1][2] - loop.sent[-2][2]) / DT > math.radians(20.0)
    limited = loop.g.limited
    held_at = loop.sent[-1][2]
    goal = held_at - math.radians(4.0)               # resume 4 deg back: the source re-anchored
    loop._next_s = loop.t
    loop.run(lambda t: {2: goal}, loop.t + 1.0)
    sent = np.array(loop.sent)[:, 2]
    vel, acc = finite_differences(list(sent[:, None]))
    assert np.all(np.abs(vel) <= CFG.vmax[2] * (1 + 1e-9)) and np.all(np.abs(acc) <= CFG.amax[2] * (1 + 1e-6))
    assert loop.g.limited == limited, "the guard had to cut ruckig's set-points after the resume"
    assert f.guard_bound == 0
    assert sent[-1] == pytest.approx(goal, abs=1e-9)
    assert sent[-2] == pytest.approx(goal, abs=1e-9)  # ... at rest


def test_linear_follower_kept():
    """TSC_MIRROR_FOLLOWER=linear: the old interpolation over one sample interval, unchanged."""
    loop = Loop("linear")
    loop.f.accept({0: 0.0}, 0.0)
    loop.f.accept({0: 0.01}, 0.010)
    d = [loop.f.desired(t, np.zeros(N))[0] for t in (0.010, 0.015, 0.020, 0.030)]
    assert d == pytest.approx([0.0, 0.005, 0.01, 0.01])
