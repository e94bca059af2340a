"""The shelf emulator and acquisition service as real processes over real pseudo-terminals."""
from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

import pytest

from conftest import wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.shelf import take as take_cli
from twin import demo as demo_format
from twin.robot import BHR_JOINTS, PLANAR_JOINTS
from twin.shelf_model import Calibration, Converter, ShelfConfig

ROOT = Path(__file__).resolve().parent.parent
SHELF = ShelfConfig.load("default")
# Upper bounds only (a wait returns as soon as its fact is seen): generous, because on two cores
# shared with other test runs a service's start-up (imports, zenoh) alone has taken over 20 s.
STARTUP_S = 90.0
WAIT_S = 40.0


def write_trajectory(path: Path, duration_s: float = 3.0) -> Path:
    """A smooth two-arm movement in robot convention (degrees), inside Table 3."""
    t = np.linspace(0, duration_s, 121)
    s = 0.5 - 0.5 * np.cos(np.pi * t / duration_s)
    amp = np.array([15.0, 8.0, 45.0, -15.0, 6.0, 40.0])
    rows = s[:, None] * amp[None, :]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", *BHR_JOINTS])
        for ti, r in zip(t, rows):
            w.writerow([f"{ti:.4f}", *(f"{x:.4f}" for x in r)])
    return path


def read_truth(path: Path, joints=BHR_JOINTS) -> dict[tuple[int, int], np.ndarray]:
    """The emulator's --truth: (boot, device seq) -> true robot-convention degrees per joint."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {(int(r["boot"]), int(r["seq"])): np.array([float(r[j]) for j in joints]) for r in rows}


def errors_against_truth(c: "Collector", truth: dict, skip: int = 100) -> np.ndarray:
    """(frames, joints) service angle - true angle, degrees: each filtered JointStates joined to its raw
    frame by the shared host stamp, and through the raw frame's device seq to the emulator's truth.
    Skips the filter's first `skip` frames (its first half second at 200 Hz)."""
    with c.lock:
        filt = joint_rows(c)
        raw = list(c.raw)
    err = [filt[r.host_time.ToNanoseconds()] - truth[(0, r.device_seq)]
           for r in raw[skip:] if r.host_time.ToNanoseconds() in filt]
    return np.array(err)


def take_request(command, name: str = "") -> tsc.TakeRequest:
    return tsc.TakeRequest(command=command, name=name)


def call_take(bus, command, name: str = "", timeout: float = WAIT_S) -> tsc.TakeReply:
    """The shelf service's reply; zenoh's own "Timeout" (a loaded machine) is no reply (TimeoutError),
    while an error reply of the service itself fails the test (RuntimeError)."""
    return take_cli.call(bus, take_request(command, name), timeout)


def take_samples(bus) -> int:
    return call_take(bus, tsc.TakeRequest.STATUS).samples


class Collector:
    """Everything the shelf service publishes, decoded, with a lock."""

    def __init__(self, bus):
        self.lock = threading.Lock()
        self.raw: list[tsc.ShelfRaw] = []
        self.joints: list = []
        self.status: list[tsc.ShelfStatus] = []
        self.demos: list[tsc.Demonstration] = []
        bus.subscribe("tsc/shelf/raw", lambda m, _: self._add(self.raw, m))
        bus.subscribe("tsc/shelf/joints", lambda m, _: self._add(self.joints, m))
        bus.subscribe("tsc/shelf/status", lambda m, _: self._add(self.status, m))
        bus.subscribe("tsc/demo/*", lambda m, _: self._add(self.demos, m))

    def _add(self, lst, m):
        with self.lock:
            lst.append(m)

    def wait(self, pred, timeout: float, what: str, also=None):
        """Poll pred(self) under the lock; on timeout fail with the last status (and `also`'s output)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if pred(self):
                    return
            time.sleep(0.05)
        with self.lock:
            last = self.status[-1] if self.status else None
        extra = f"\n{also.module} output:\n{also.output()[-2000:]}" if also is not None else ""
        raise AssertionError(f"timed out waiting for {what}; last status: {last}{extra}")


def emulator_args(tmp_path: Path, *extra: str) -> list[str]:
    return ["--link", str(tmp_path / "shelf-link"), "--truth", str(tmp_path / "truth.csv"),
            "--manifest", str(tmp_path / "manifest.json"), *extra]


def service_args(tmp_path: Path, *extra: str) -> list[str]:
    return ["--port", str(tmp_path / "shelf-link"), "--calibration-dir", str(tmp_path / "cal"),
            "--demo-dir", str(tmp_path / "demos"), *extra]


def joint_rows(c: Collector) -> dict[int, np.ndarray]:
    """host stamp (ns) -> filtered robot angles in degrees."""
    return {m.timestamp.ToNanoseconds(): np.degrees([j.position for j in m.joints]) for m in c.joints}


def test_tracks_ground_truth_and_kalman_beats_raw(tmp_path, start_service, bus):
    traj = write_trajectory(tmp_path / "move.csv")
    c = Collector(bus)
    # Calibration is its own test: here the board's zero is the nominal one, so what is scored is
    # noise, vibration and the filter.
    emu = start_service("emulators.shelf",
                        *emulator_args(tmp_path, "--trajectory", str(traj), "--zero-offset-counts", "0", "--seed", "3"))
    # an unattended take, ended by the --max-take guard before its own 30 s are up
    svc = start_service("services.shelf", *service_args(tmp_path, "--take", "unattended", "--take-after", "0.2",
                                                        "--take-duration", "30", "--max-take", "1.0"))
    svc.wait_for_output("shelf: connected to", timeout=STARTUP_S)
    c.wait(lambda c: len(c.joints) >= 1000, WAIT_S, "1000 joint messages (5 s at 200 Hz)")
    c.wait(lambda c: len(c.demos) == 1, WAIT_S, "the unattended take on tsc/demo/unattended")
    assert c.demos[0].name == "unattended" and 150 <= len(c.demos[0].samples) <= 210
    svc.stop()
    emu.stop()  # flushes the truth file
    truth = read_truth(tmp_path / "truth.csv")
    # The truth comes from the emulator's own board model (not twin.shelf_model): a sign, offset or
    # gain error in the service's conversion or the shelf config is a bias here.
    err = errors_against_truth(c, truth)
    bias, rmse = err.mean(axis=0), np.sqrt(np.mean(np.square(err), axis=0))
    print("per joint bias (deg):", np.round(bias, 3), "RMSE (deg):", np.round(rmse, 3))
    assert len(err) > 800
    # measured: |bias| <= 0.09 deg (filter lag, the nominal gain's rounding), RMSE <= 0.17 deg; a 1 deg
    # offset, a 2 % gain error or a flipped sign is far outside
    assert np.abs(bias).max() < 0.25, dict(zip(SHELF.joint_names, np.round(bias, 3)))
    assert rmse.max() < 0.35, dict(zip(SHELF.joint_names, np.round(rmse, 3)))
    conv = Converter(SHELF, Calibration.nominal(SHELF))
    with c.lock:
        filt = joint_rows(c)
        raw = list(c.raw)
    assert [m.joints[0].name for m in c.joints[:1]] == ["l_shoulder_pitch"]
    with c.lock:
        filt_vel = {m.timestamp.ToNanoseconds(): np.degrees([j.velocity for j in m.joints]) for m in c.joints}
    err_raw, err_kf, err_vel, err_vel_raw = [], [], [], []
    prev_raw = None
    for r in raw[100:]:  # past the filter's first half second
        stamp = r.host_time.ToNanoseconds()
        if stamp not in filt:
            continue
        true = truth[(0, r.device_seq)]
        rad, valid = conv.robot_rad(list(r.counts))
        assert valid.all()
        err_raw.append(np.degrees(rad) - true)
        err_kf.append(filt[stamp] - true)
        if (0, r.device_seq + 1) in truth and (0, r.device_seq - 1) in truth:
            true_vel = (truth[(0, r.device_seq + 1)] - truth[(0, r.device_seq - 1)]) / 0.010
            err_vel.append(filt_vel[stamp] - true_vel)
            if prev_raw is not None and prev_raw[0] == r.device_seq - 1:
                err_vel_raw.append((np.degrees(rad) - prev_raw[1]) / 0.005 - true_vel)
        prev_raw = (r.device_seq, np.degrees(rad))
    assert len(err_kf) > 800
    rmse_raw = float(np.sqrt(np.mean(np.square(err_raw))))
    rmse_kf = float(np.sqrt(np.mean(np.square(err_kf))))
    print(f"RMSE raw {rmse_raw:.3f} deg, Kalman {rmse_kf:.3f} deg, ratio {rmse_kf / rmse_raw:.2f}")
    assert 0.3 < rmse_raw < 1.5, "the emulator's noise model changed"
    assert rmse_kf <= 0.4 * rmse_raw
    assert np.abs(err_kf).max() < 3.0  # it tracks the movement, it does not just smooth it away
    # velocities: far better than differencing the raw angles, and in deg/s of the real movement
    rmse_vel = float(np.sqrt(np.mean(np.square(err_vel))))
    rmse_vel_raw = float(np.sqrt(np.mean(np.square(err_vel_raw))))
    print(f"velocity RMSE: Kalman {rmse_vel:.2f} deg/s, raw differences {rmse_vel_raw:.1f} deg/s")
    assert rmse_vel < 0.1 * rmse_vel_raw and rmse_vel < 10.0


def test_fault_storm_counters_equal_injected(tmp_path, start_service, bus):
    c = Collector(bus)
    emu = start_service("emulators.shelf", *emulator_args(
        tmp_path, "--burst", "--rate", "1000", "--frames", "22000", "--seed", "11",
        "--corrupt-rate", "0.06", "--malformed-rate", "0.06", "--garbage-rate", "0.06", "--drop-rate", "0.06",
        "--dead-spots", "4", "--dead-spot-width-deg", "2.0", "--vanish-count", "12", "--vanish-frames", "1700",
        "--vanish-for", "0.2", "--noise-deg", "0.5"))
    svc = start_service("services.shelf", *service_args(tmp_path, "--rate", "1000"))
    svc.wait_for_output("shelf: connected to", timeout=STARTUP_S)
    emu.wait_for_output("shelf emulator: stopped after", timeout=240)
    m = json.loads((tmp_path / "manifest.json").read_text())
    print({k: v for k, v in m.items() if isinstance(v, int)})
    for kind in ("frames_corrupted", "frames_malformed", "frames_dropped", "garbage_bursts", "dead_spot_samples"):
        assert m[kind] >= 1000, kind
    assert m["vanishes"] == 12 and m["frames_unsent"] == 0
    c.wait(lambda c: c.status and c.status[-1].frames_good == m["frames_intact"], WAIT_S,
           f"frames_good == {m['frames_intact']}", also=emu)
    with c.lock:
        n_status = len(c.status)
    c.wait(lambda c: len(c.status) >= n_status + 2, WAIT_S, "two more status periods")  # nothing late may change the counts
    assert svc.proc.poll() is None, "the service died"
    with c.lock:
        st = c.status[-1]
        joints = list(c.joints)
    assert st.frames_good == m["frames_intact"]                              # every intact frame accepted
    assert st.frames_bad_crc == m["frames_corrupted"]                        # every damaged one rejected
    assert st.frames_malformed == m["frames_malformed"]
    assert st.bytes_skipped == m["expected_bytes_skipped"]
    assert st.gaps == m["expected_gaps"]
    assert st.rejected_samples == m["dead_spot_samples"]
    assert st.reconnects == m["vanishes"]
    # nothing the service published is NaN or outside what the joints can do
    lo, hi = Converter(SHELF, Calibration.nominal(SHELF)).robot_limits_rad()
    # tsc/shelf/joints is best-effort (DROP): in burst mode the service outruns this subscriber's
    # Python callback, so only a share arrives; every one that does is checked.
    assert len(joints) > 0.3 * m["frames_intact"]
    pos = np.array([[j.position for j in js.joints] for js in joints])
    vel = np.array([[j.velocity for j in js.joints] for js in joints])
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))
    assert np.all(pos >= lo - 1e-12) and np.all(pos <= hi + 1e-12)


def test_unplug_replug_reconnects_and_reports_outage(tmp_path, start_service, bus):
    traj = write_trajectory(tmp_path / "move.csv")
    c = Collector(bus)
    start_service("emulators.shelf", *emulator_args(
        tmp_path, "--trajectory", str(traj), "--vanish-every", "1.5", "--vanish-for", "0.8"))
    svc = start_service("services.shelf", *service_args(tmp_path))
    svc.wait_for_output("shelf: connected to", timeout=STARTUP_S)
    c.wait(lambda c: len(c.joints) > 20, WAIT_S, "joints flowing")
    # A take that spans an unplug whenever it starts: the board streams at most 1.5 s (300 samples)
    # between unplugs, so 700 samples hold two streaming periods and the outage between them.
    assert call_take(bus, tsc.TakeRequest.START, "across").ok
    wait_until(lambda: take_samples(bus) >= 700, 3 * WAIT_S, "700 samples in the take")
    reply = call_take(bus, tsc.TakeRequest.STOP, "across")  # named: a retried STOP is idempotent
    assert reply.ok, reply
    take = demo_format.load(reply.path)
    assert np.all(np.diff(take.t_s) > 0)
    assert np.diff(take.t_s).max() > 0.5  # the take's clock runs on across the outage, no splice
    assert float(take.metadata["outage_s"]) > 0.5
    c.wait(lambda c: len(c.demos) == 1, WAIT_S, "the take announced")
    # the link's own report: outages seen, counted, reconnected by itself
    c.wait(lambda c: c.status[-1].connected and c.status[-1].reconnects >= 1, WAIT_S, "reconnected")
    with c.lock:
        st = c.status[-1]
        assert any(not s.connected for s in c.status[1:])
    assert st.outage_s >= 0.5, st
    assert st.last_error
    assert svc.output().count("shelf: connected to") >= 2


def test_calibrate_zero_pose_within_half_degree(tmp_path, start_service, bus):
    c = Collector(bus)
    start_service("emulators.shelf", *emulator_args(tmp_path, "--hold-zero", "30", "--seed", "5"))
    link = tmp_path / "shelf-link"
    wait_until(link.exists, STARTUP_S, "the emulator's link")
    cal_dir = tmp_path / "cal"
    run = subprocess.run([sys.executable, "-m", "services.shelf", "calibrate", "--port", str(link),
                          "--calibration-dir", str(cal_dir), "--duration", "2"],
                         cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stdout + run.stderr
    cal = json.loads((cal_dir / "default.json").read_text())
    assert cal["method"] == "zero-pose capture"
    svc = start_service("services.shelf", *service_args(tmp_path))
    svc.wait_for_output("calibration: zero-pose capture", timeout=STARTUP_S)
    c.wait(lambda c: len(c.joints) >= 300, WAIT_S, "300 joint messages")
    with c.lock:
        angles = np.array(list(joint_rows(c).values())[100:])
    zero_pose_robot = np.array([ch.offset_deg for ch in SHELF.mapped])  # shelf 0 = arms drooping
    err = np.abs(angles.mean(axis=0) - zero_pose_robot)
    print("zero-pose error after calibration (deg):", np.round(err, 3))
    assert err.max() <= 0.5
    # the board's zero is really off: without the calibration the same pose reads wrong
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    true_zero = np.array(manifest["true_calibration"]["zero_count"])
    nominal_err = np.abs((true_zero - Calibration.nominal(SHELF).zero_count) * 0.0732)[[0, 1, 3, 6, 7, 9]]
    assert nominal_err.max() > 1.0


def test_calibrate_refuses_if_the_arm_moved(tmp_path, start_service):
    traj = write_trajectory(tmp_path / "move.csv", duration_s=2.0)
    start_service("emulators.shelf", *emulator_args(tmp_path, "--trajectory", str(traj)))
    link = tmp_path / "shelf-link"
    wait_until(link.exists, STARTUP_S, "the emulator's link")
    run = subprocess.run([sys.executable, "-m", "services.shelf", "calibrate", "--port", str(link),
                          "--calibration-dir", str(tmp_path / "cal"), "--duration", "1.5"],
                         cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert run.returncode == 1, run.stdout + run.stderr
    assert "moved" in run.stderr
    assert not (tmp_path / "cal" / "default.json").exists()


def test_take_saved_reloads_and_is_announced(tmp_path, start_service, bus, zenoh_port):
    traj = write_trajectory(tmp_path / "move.csv")
    c = Collector(bus)
    start_service("emulators.shelf", *emulator_args(tmp_path, "--trajectory", str(traj)))
    svc = start_service("services.shelf", *service_args(tmp_path, "--accel-std", "35"))
    svc.wait_for_output("shelf: connected to", timeout=STARTUP_S)
    c.wait(lambda c: len(c.joints) >= 50, WAIT_S, "joints flowing")
    env_port = ["--zenoh-port", str(zenoh_port)]
    t_start = time.monotonic()
    env_port = [*env_port, "--timeout", str(WAIT_S)]
    cli = subprocess.run([sys.executable, "-m", "services.shelf", "take", "start", "steer_test", *env_port],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0 and "ok" in cli.stdout, cli.stdout + cli.stderr
    # a second START while one runs, and a bad name, are refused and change nothing
    again = call_take(bus, tsc.TakeRequest.START, "other")
    assert not again.ok and "already running" in again.message
    wait_until(lambda: take_samples(bus) > 300, WAIT_S, "300 samples in the take (1.5 s at 200 Hz)")
    cli = subprocess.run([sys.executable, "-m", "services.shelf", "take", "stop", "steer_test", *env_port],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stdout + cli.stderr
    wall_s = time.monotonic() - t_start
    c.wait(lambda c: len(c.demos) == 1, WAIT_S, "the take announced on tsc/demo/steer_test")
    announced = c.demos[0]
    path = Path(announced.path)
    assert path == tmp_path / "demos" / "steer_test.demo.pb" and path.exists()
    loaded = demo_format.load(path)
    from_bus = demo_format.Demo.from_proto(announced)
    assert loaded.name == "steer_test" and loaded.source == "shelf:default"
    assert loaded.joint_names == list(BHR_JOINTS)
    np.testing.assert_array_equal(loaded.positions_rad, from_bus.positions_rad)
    np.testing.assert_array_equal(loaded.velocities_rad_s, from_bus.velocities_rad_s)
    np.testing.assert_array_equal(loaded.t_s, from_bus.t_s)
    assert loaded.metadata == from_bus.metadata and loaded.metadata["shelf_id"] == "default"
    assert loaded.filter["accel_std_deg_s2"] == 35.0
    assert loaded.calibration["method"] == "nominal" and len(loaded.calibration["zero_count"]) == 20
    assert 1.4 < loaded.duration_s < wall_s and len(loaded.t_s) > 250
    np.testing.assert_allclose(np.diff(loaded.t_s), 0.005, atol=1e-9)  # device clock, 200 Hz
    # what was saved is exactly what was published while the take ran
    with c.lock:
        published = {tuple(np.round([j.position for j in m.joints], 12)) for m in c.joints}
    saved = [tuple(np.round(p, 12)) for p in loaded.positions_rad]
    assert sum(p in published for p in saved) >= 0.95 * len(saved)
    # a STOP of the take just saved (its reply lost, or the service saved it first) gets the same reply
    retried = call_take(bus, tsc.TakeRequest.STOP, "steer_test")
    assert retried.ok and retried.path == str(path) and retried.samples == len(loaded.t_s), retried
    assert len(list((tmp_path / "demos").iterdir())) == 1
    # an unnamed STOP, or one naming another take, has nothing to stop
    assert not call_take(bus, tsc.TakeRequest.STOP).ok
    assert not call_take(bus, tsc.TakeRequest.STOP, "other").ok
    bad = call_take(bus, tsc.TakeRequest.START, "../evil")
    assert not bad.ok


def test_a_take_running_at_ctrl_c_is_saved(tmp_path, start_service, bus):
    """Ctrl-C of the whole set reaches the shelf and the take's STOP at the same moment (CI caught the
    STOP's announcement failing on the closing session). Whichever wins, the take is on disk."""
    traj = write_trajectory(tmp_path / "move.csv")
    c = Collector(bus)
    start_service("emulators.shelf", *emulator_args(tmp_path, "--trajectory", str(traj)))
    svc = start_service("services.shelf", *service_args(tmp_path))
    svc.wait_for_output("shelf: connected to", timeout=STARTUP_S)
    c.wait(lambda c: len(c.joints) >= 50, WAIT_S, "joints flowing")
    assert call_take(bus, tsc.TakeRequest.START, "cut_short").ok
    wait_until(lambda: take_samples(bus) > 100, WAIT_S, "100 samples in the take")
    path = tmp_path / "demos" / "cut_short.demo.pb"
    svc.proc.send_signal(signal.SIGINT)
    try:
        reply = call_take(bus, tsc.TakeRequest.STOP, "cut_short", timeout=5.0)
    except TimeoutError:
        reply = None  # the service was already gone; it saved the take itself on the way out
    # An error reply (RuntimeError) fails the test. A reply, from before, during or after the
    # service's own save, says the take is saved, and where.
    if reply is not None:
        assert reply.ok and reply.path == str(path), reply
    # It exits by itself: a second SIGINT (svc.stop) landing in the interpreter's exit would kill it.
    assert svc.proc.wait(STARTUP_S) == 0, svc.output()[-3000:]
    loaded = demo_format.load(path)
    assert len(loaded.t_s) > 100
    if reply is not None:
        assert reply.samples == len(loaded.t_s)
    assert "Traceback" not in svc.output(), svc.output()[-3000:]


def short_connections(c: Collector, per: int) -> list[tuple[int, list[int]]]:
    """(connection number, its device seqs) for each connection that did not deliver seq 0..per-1:
    whether a lost frame was a connection's first (the host's flush on open) or its last (the drain
    before the unplug)."""
    with c.lock:
        seqs = [r.device_seq for r in c.raw]
    runs, cur = [], []
    for s in seqs:
        if cur and s <= cur[-1]:
            runs.append(cur)
            cur = []
        cur.append(s)
    runs.append(cur)
    return [(i, r) for i, r in enumerate(runs[:-1]) if r != list(range(per))]


# The soak's own limit: 1,000 cycles take ~1 min on a quiet machine, 3.5 min at load 25.
@pytest.mark.parametrize("unplugs", [300, pytest.param(1000, marks=[pytest.mark.soak, pytest.mark.timeout(900)])])
def test_unplugs_are_all_survived(tmp_path, start_service, bus, unplugs):
    """The vanishing device, hundreds of times in `make test`, 1,000 in `make soak`: every outage is
    reconnected by itself and counted, every intact frame still accepted (the storm above covers the
    other fault kinds >= 1,000 times). The emulator's drain before each unplug is exact (no 0.2 s
    settling) and the service retries after 10 ms, so a cycle takes ~50 ms instead of ~0.28 s."""
    c = Collector(bus)
    per = 15
    emu = start_service("emulators.shelf", *emulator_args(
        tmp_path, "--burst", "--rate", "1000", "--frames", str(per * (unplugs + 1) + 500), "--seed", "5",
        "--vanish-count", str(unplugs), "--vanish-frames", str(per), "--vanish-for", "0.005",
        "--noise-deg", "0.5"))
    svc = start_service("services.shelf", *service_args(tmp_path, "--rate", "1000", "--retry-first", "0.01"))
    svc.wait_for_output("shelf: connected to", timeout=STARTUP_S)
    t0 = time.monotonic()
    emu.wait_for_output("shelf emulator: stopped after", timeout=0.5 * unplugs + 30)
    print(f"{unplugs} unplugs in {time.monotonic() - t0:.1f} s "
          f"({1e3 * (time.monotonic() - t0) / unplugs:.0f} ms per cycle)")
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["vanishes"] == unplugs and m["frames_unsent"] == 0
    try:
        c.wait(lambda c: c.status and c.status[-1].frames_good == m["frames_intact"], WAIT_S,
               f"frames_good == {m['frames_intact']}", also=emu)
    except AssertionError as e:
        raise AssertionError(f"{e}\nconnections whose frames are not seq 0..{per - 1} (from {topics.SHELF_RAW}, "
                             f"a DROP stream, so a hint only): {short_connections(c, per)}") from None
    with c.lock:
        n_status = len(c.status)
    c.wait(lambda c: len(c.status) >= n_status + 2, WAIT_S, "two more status periods")
    assert svc.proc.poll() is None, "the service died"
    with c.lock:
        st = c.status[-1]
    assert st.reconnects == unplugs
    assert st.frames_good == m["frames_intact"]
    assert st.outage_s > 0


def test_kalman_restarts_after_a_silence(tmp_path, start_service, bus):
    """The firmware stalls for 0.7 s with the link up and its clock running on (README: after a
    silence > 0.5 s the filter restarts): the first sample after it is a fresh filter state
    (velocity exactly 0), not a prediction across the gap, and no START was needed (< 1 s)."""
    traj = write_trajectory(tmp_path / "move.csv")
    c = Collector(bus)
    emu = start_service("emulators.shelf", *emulator_args(
        tmp_path, "--trajectory", str(traj), "--stall-after", "2.0", "--stall-for", "0.7"))
    svc = start_service("services.shelf", *service_args(tmp_path))
    svc.wait_for_output("shelf: connected to", timeout=STARTUP_S)
    c.wait(lambda c: len(c.joints) >= 20, WAIT_S, "joints flowing")
    assert call_take(bus, tsc.TakeRequest.START, "stall").ok
    emu.wait_for_output("shelf emulator: stalled for", timeout=STARTUP_S)
    with c.lock:
        n = len(c.joints)
    c.wait(lambda c: len(c.joints) > n + 200, WAIT_S, "joints flowing again after the stall")
    reply = call_take(bus, tsc.TakeRequest.STOP, "stall")
    assert reply.ok, reply
    take = demo_format.load(reply.path)
    gaps = np.flatnonzero(np.diff(take.t_s) > 0.5)
    assert len(gaps) == 1, np.diff(take.t_s).max()
    after = gaps[0] + 1
    assert 0.65 < take.t_s[after] - take.t_s[after - 1] < 0.8  # the device clock's 0.7 s + one period
    assert np.all(take.velocities_rad_s[after] == 0.0), take.velocities_rad_s[after]
    # ... which no running filter produces: elsewhere the velocities are never all exactly 0
    others = np.delete(take.velocities_rad_s, after, axis=0)
    assert not np.any(np.all(others == 0.0, axis=1))
    svc.stop()
    emu.stop()
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["stalls"] == 1 and m["commands"].get("START") == 1, m["commands"]
    with c.lock:
        st = c.status[-1]
    assert st.reconnects == 0 and st.gaps == 0, st


def test_start_and_rate_resent_after_a_board_reboot(tmp_path, start_service, bus):
    """The MCU resets with the link up (a UART bridge stays enumerated): it is idle at its power-up
    200 Hz until START. After 1 s without frames the service sends SET_RATE and START again, so the
    board streams at the service's 100 Hz once more, and the restarted sequence is a new sequence,
    not 65,000 gaps."""
    traj = write_trajectory(tmp_path / "move.csv")
    c = Collector(bus)
    emu = start_service("emulators.shelf", *emulator_args(
        tmp_path, "--trajectory", str(traj), "--reboot-after", "1.5"))
    svc = start_service("services.shelf", *service_args(tmp_path, "--rate", "100"))
    emu.wait_for_output("shelf emulator: rebooted in place", timeout=STARTUP_S)

    def reboot_index(raw) -> int | None:
        """Index of the first raw frame of the new boot (its device seq starts again)."""
        return next((i for i in range(1, len(raw)) if raw[i].device_seq < raw[i - 1].device_seq), None)

    c.wait(lambda c: (i := reboot_index(c.raw)) is not None and len(c.raw) - i >= 100, WAIT_S,
           "100 frames after the reboot")
    with c.lock:
        raw = list(c.raw)
        st = c.status[-1]
    cut = reboot_index(raw)
    silence_s = (raw[cut].host_time.ToNanoseconds() - raw[cut - 1].host_time.ToNanoseconds()) / 1e9
    assert 1.0 <= silence_s < 3.0, silence_s  # restart_after_s = 1 s, then the board answers
    assert raw[cut].device_seq < 5
    # the rate it streams at after the reboot is the service's, not the board's power-up default
    steps = [b.device_time_us - a.device_time_us for a, b in zip(raw[cut:], raw[cut + 1:])
             if b.device_seq == a.device_seq + 1]
    assert len(steps) > 50 and set(steps) == {10_000}, sorted(set(steps))
    assert st.reconnects == 0 and st.gaps == 0 and st.connected, st
    svc.stop()
    emu.stop()
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["resets"] == 1
    assert m["commands"].get("START", 0) >= 2 and m["commands"].get("SET_RATE", 0) >= 2, m["commands"]


def test_planar_shelf_plays_the_exp1_arc(tmp_path, start_service, bus):
    """The 3-channel planar shelf (exp1's theta_o/a/b): the exp1 arc, played on the emulator's
    own planar board, comes out of `--shelf planar` as the arc itself."""
    c = Collector(bus)
    emu = start_service("emulators.shelf", *emulator_args(
        tmp_path, "--demo", "exp1-arc", "--zero-offset-counts", "0", "--seed", "2"))
    emu.wait_for_output("service needs --shelf planar", timeout=STARTUP_S)
    svc = start_service("services.shelf", *service_args(tmp_path, "--shelf", "planar"))
    svc.wait_for_output("shelf: shelf planar (3 joints from 3 channels)", timeout=STARTUP_S)
    c.wait(lambda c: len(c.joints) >= 1100, WAIT_S, "1100 joint messages (the 4.9 s arc at 200 Hz)")
    svc.stop()
    emu.stop()
    with c.lock:
        assert [j.name for j in c.joints[-1].joints] == list(PLANAR_JOINTS)
        assert {len(r.counts) for r in c.raw} == {3}
    truth = read_truth(tmp_path / "truth.csv", PLANAR_JOINTS)
    err = errors_against_truth(c, truth)
    played = np.array([truth[k] for k in sorted(truth)])
    assert np.ptp(played, axis=0).min() > 30  # the arc moves every joint by tens of degrees
    bias, rmse = err.mean(axis=0), np.sqrt(np.mean(np.square(err), axis=0))
    print("planar bias (deg):", np.round(bias, 3), "RMSE (deg):", np.round(rmse, 3))
    assert len(err) > 800
    # measured: |bias| <= 0.06 deg, RMSE <= 0.38 deg (the arc is fast: the filter lags a little)
    assert np.abs(bias).max() < 0.25 and rmse.max() < 0.6
