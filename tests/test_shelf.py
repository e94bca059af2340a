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

from schemas.gen import tsc_pb2 as tsc
from twin.shelf_model import Calibration, Converter, ShelfConfig
from twin import demo as demo_format
from twin.robot import BHR_JOINTS

ROOT = Path(__file__).resolve().parent.parent
SHELF = ShelfConfig.load("default")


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


def read_truth(path: Path) -> dict[tuple[int, int], np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {(int(r["boot"]), int(r["seq"])): np.array([float(r[j]) for j in BHR_JOINTS]) for r in rows}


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

    def wait(self, pred, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if pred(self):
                    return
            time.sleep(0.05)
        with self.lock:
            last = self.status[-1] if self.status else None
        raise AssertionError(f"timed out waiting for {what}; last status: {last}")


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
    emu = start_service("services.shelf.emulator",
                        *emulator_args(tmp_path, "--trajectory", str(traj), "--zero-offset-counts", "0", "--seed", "3"))
    # an unattended take, ended by the --max-take guard before its own 30 s are up
    svc = start_service("services.shelf", *service_args(tmp_path, "--take", "unattended", "--take-after", "0.2",
                                                        "--take-duration", "30", "--max-take", "1.0"))
    svc.wait_for_output("shelf: connected to")
    c.wait(lambda c: len(c.joints) >= 1000, 20, "1000 joint messages (5 s at 200 Hz)")
    c.wait(lambda c: len(c.demos) == 1, 5, "the unattended take on tsc/demo/unattended")
    assert c.demos[0].name == "unattended" and 150 <= len(c.demos[0].samples) <= 210
    svc.stop()
    emu.stop()  # flushes the truth file
    truth = read_truth(tmp_path / "truth.csv")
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
    emu = start_service("services.shelf.emulator", *emulator_args(
        tmp_path, "--burst", "--rate", "1000", "--frames", "22000", "--seed", "11",
        "--corrupt-rate", "0.06", "--malformed-rate", "0.06", "--garbage-rate", "0.06", "--drop-rate", "0.06",
        "--dead-spots", "4", "--dead-spot-width-deg", "2.0", "--vanish-count", "12", "--vanish-frames", "1700",
        "--vanish-for", "0.2", "--noise-deg", "0.5"))
    svc = start_service("services.shelf", *service_args(tmp_path, "--rate", "1000"))
    svc.wait_for_output("shelf: connected to")
    emu.wait_for_output("shelf emulator: stopped after", timeout=120)
    m = json.loads((tmp_path / "manifest.json").read_text())
    print({k: v for k, v in m.items() if isinstance(v, int)})
    for kind in ("frames_corrupted", "frames_malformed", "frames_dropped", "garbage_bursts", "dead_spot_samples"):
        assert m[kind] >= 1000, kind
    assert m["vanishes"] == 12 and m["frames_unsent"] == 0
    c.wait(lambda c: c.status and c.status[-1].frames_good == m["frames_intact"], 30,
           f"frames_good == {m['frames_intact']}")
    time.sleep(1.2)  # one more status period: nothing late may change the counts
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
    start_service("services.shelf.emulator", *emulator_args(
        tmp_path, "--trajectory", str(traj), "--vanish-every", "1.5", "--vanish-for", "0.8"))
    svc = start_service("services.shelf", *service_args(tmp_path))
    svc.wait_for_output("shelf: connected to")
    # a take that spans the unplug
    c.wait(lambda c: len(c.joints) > 20, 10, "joints flowing")
    assert bus.call("tsc/shelf/take", tsc.TakeRequest(command=tsc.TakeRequest.START, name="across")).ok
    c.wait(lambda c: any(not s.connected for s in c.status[1:]), 10, "a status showing the outage")
    c.wait(lambda c: c.status[-1].connected and c.status[-1].reconnects >= 1, 10, "reconnected")
    with c.lock:
        n_before = len(c.joints)
    c.wait(lambda c: len(c.joints) > n_before + 100, 10, "joints flowing again after the replug")
    with c.lock:
        st = c.status[-1]
    assert st.outage_s >= 0.5, st
    assert st.last_error
    assert svc.output().count("shelf: connected to") >= 2
    assert bus.call("tsc/shelf/take", tsc.TakeRequest(command=tsc.TakeRequest.STOP)).ok
    c.wait(lambda c: len(c.demos) == 1, 10, "the take")
    take = demo_format.Demo.from_proto(c.demos[0])
    assert float(take.metadata["outage_s"]) > 0.5
    assert np.all(np.diff(take.t_s) > 0)
    assert np.diff(take.t_s).max() > 0.5  # the take's clock runs on across the outage, no splice


def test_calibrate_zero_pose_within_half_degree(tmp_path, start_service, bus):
    c = Collector(bus)
    start_service("services.shelf.emulator", *emulator_args(tmp_path, "--hold-zero", "30", "--seed", "5"))
    link = tmp_path / "shelf-link"
    deadline = time.monotonic() + 10
    while not link.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    cal_dir = tmp_path / "cal"
    run = subprocess.run([sys.executable, "-m", "services.shelf", "calibrate", "--port", str(link),
                          "--calibration-dir", str(cal_dir), "--duration", "2"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    cal = json.loads((cal_dir / "default.json").read_text())
    assert cal["method"] == "zero-pose capture"
    svc = start_service("services.shelf", *service_args(tmp_path))
    svc.wait_for_output("calibration: zero-pose capture")
    c.wait(lambda c: len(c.joints) >= 300, 15, "300 joint messages")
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
    start_service("services.shelf.emulator", *emulator_args(tmp_path, "--trajectory", str(traj)))
    link = tmp_path / "shelf-link"
    deadline = time.monotonic() + 10
    while not link.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    run = subprocess.run([sys.executable, "-m", "services.shelf", "calibrate", "--port", str(link),
                          "--calibration-dir", str(tmp_path / "cal"), "--duration", "1.5"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 1, run.stdout + run.stderr
    assert "moved" in run.stderr
    assert not (tmp_path / "cal" / "default.json").exists()


def test_take_saved_reloads_and_is_announced(tmp_path, start_service, bus, zenoh_port):
    traj = write_trajectory(tmp_path / "move.csv")
    c = Collector(bus)
    start_service("services.shelf.emulator", *emulator_args(tmp_path, "--trajectory", str(traj)))
    svc = start_service("services.shelf", *service_args(tmp_path, "--accel-std", "35"))
    svc.wait_for_output("shelf: connected to")
    c.wait(lambda c: len(c.joints) >= 50, 10, "joints flowing")
    env_port = ["--zenoh-port", str(zenoh_port)]
    t_start = time.monotonic()
    cli = subprocess.run([sys.executable, "-m", "services.shelf", "take", "start", "steer_test", *env_port],
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert cli.returncode == 0 and "ok" in cli.stdout, cli.stdout + cli.stderr
    # a second START while one runs, and a bad name, are refused and change nothing
    again = bus.call("tsc/shelf/take", tsc.TakeRequest(command=tsc.TakeRequest.START, name="other"))
    assert not again.ok and "already running" in again.message
    time.sleep(1.5)
    status = bus.call("tsc/shelf/take", tsc.TakeRequest(command=tsc.TakeRequest.STATUS))
    assert status.ok and status.samples > 100
    cli = subprocess.run([sys.executable, "-m", "services.shelf", "take", "stop", *env_port],
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert cli.returncode == 0, cli.stdout + cli.stderr
    wall_s = time.monotonic() - t_start
    c.wait(lambda c: len(c.demos) == 1, 10, "the take announced on tsc/demo/steer_test")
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
    stop_again = bus.call("tsc/shelf/take", tsc.TakeRequest(command=tsc.TakeRequest.STOP))
    assert not stop_again.ok
    bad = bus.call("tsc/shelf/take", tsc.TakeRequest(command=tsc.TakeRequest.START, name="../evil"))
    assert not bad.ok


def test_a_take_running_at_ctrl_c_is_saved(tmp_path, start_service, bus):
    """Ctrl-C of the whole set reaches the shelf and the take's STOP at the same moment (CI caught the
    STOP's announcement failing on the closing session). Whichever wins, the take is on disk."""
    traj = write_trajectory(tmp_path / "move.csv")
    c = Collector(bus)
    start_service("services.shelf.emulator", *emulator_args(tmp_path, "--trajectory", str(traj)))
    svc = start_service("services.shelf", *service_args(tmp_path))
    svc.wait_for_output("shelf: connected to")
    c.wait(lambda c: len(c.joints) >= 50, 10, "joints flowing")
    assert bus.call("tsc/shelf/take", tsc.TakeRequest(command=tsc.TakeRequest.START, name="cut_short")).ok
    time.sleep(1.0)
    svc.proc.send_signal(signal.SIGINT)
    try:
        reply = bus.call("tsc/shelf/take", tsc.TakeRequest(command=tsc.TakeRequest.STOP, name="cut_short"),
                         timeout=2.0)
        assert reply.ok, reply.message  # if the service answered at all, it saved the take
    except (TimeoutError, RuntimeError):
        pass  # the service was already gone; it saved the take itself on the way out
    assert svc.stop() == 0, svc.output()[-3000:]
    loaded = demo_format.load(tmp_path / "demos" / "cut_short.demo.pb")
    assert len(loaded.t_s) > 100
    assert "Traceback" not in svc.output(), svc.output()[-3000:]


def test_a_thousand_unplugs_are_all_survived(tmp_path, start_service, bus):
    """The vanishing device, 1,000 times: every outage is reconnected by itself and counted, every
    intact frame still accepted (the storm above covers the other fault kinds >= 1,000 times)."""
    c = Collector(bus)
    emu = start_service("services.shelf.emulator", *emulator_args(
        tmp_path, "--burst", "--rate", "1000", "--frames", "16000", "--seed", "5",
        "--vanish-count", "1000", "--vanish-frames", "15", "--vanish-for", "0.005", "--noise-deg", "0.5"))
    svc = start_service("services.shelf", *service_args(tmp_path, "--rate", "1000"))
    svc.wait_for_output("shelf: connected to")
    emu.wait_for_output("shelf emulator: stopped after", timeout=400)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["vanishes"] == 1000 and m["frames_unsent"] == 0
    c.wait(lambda c: c.status and c.status[-1].frames_good == m["frames_intact"], 30,
           f"frames_good == {m['frames_intact']}")
    time.sleep(1.2)
    assert svc.proc.poll() is None, "the service died"
    with c.lock:
        st = c.status[-1]
    assert st.reconnects == 1000
    assert st.frames_good == m["frames_intact"]
    assert st.outage_s > 0
