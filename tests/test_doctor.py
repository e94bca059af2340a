"""`tsc doctor` against the emulators as real processes (emulators.drives on this test's emulated CAN
bus, emulators.shelf on a pty), against configs edited to differ, and against nothing at all; the
parts that need hardware this host lacks (a SocketCAN controller, a port that is not a shelf) on
what they parse."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.shelf import protocol
from services.tsc import doctor
from twin import robot_config
from twin.shelf_model import ShelfConfig

ROOT = Path(__file__).resolve().parent.parent
BHR = json.loads(robot_config.DEFAULT_ROBOT.read_text())
EDS = robot_config.load().eds


def run_doctor(port: int, *args: str, timeout: float = 60.0) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "services.tsc", "doctor", *args], cwd=ROOT, capture_output=True,
                       text=True, timeout=timeout, env=dict(os.environ, TSC_ZENOH_PORT=str(port), PYTHONPATH=str(ROOT)))
    return p, time.monotonic() - t0


def robot_copy(tmp_path: Path, eds: Path = EDS, **node_ids: int) -> Path:
    """twin/robots/bhr.json in tmp_path, its EDS named by absolute path, some joints' node ids changed."""
    raw = json.loads(json.dumps(BHR))
    raw["eds"] = str(eds)
    for j in raw["joints"]:
        j["node_id"] = node_ids.get(j["name"], j["node_id"])
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(raw))
    return path


def test_everything_matches(tmp_path, zenoh_port, start_drives, start_service):
    start_drives()
    link = tmp_path / "shelf-link"
    start_service("emulators.shelf", "--link", str(link)).wait_for_output("serving on")
    p, took = run_doctor(zenoh_port, "--shelf-port", str(link), "--seconds", "1")
    out = p.stdout
    assert p.returncode == 0, out + p.stderr
    for j in BHR["joints"]:   # identity and device type of each of the 6, from the drives themselves
        assert re.search(rf"^  {j['node_id']}\s+{j['name']}\s+0x00020192\s+0x00000000\s+0x00000402\s+0x00010000\s",
                         out, re.M), out
    assert "handshake: SET_RATE ok (200 Hz), START ok, STOP ok" in out
    # the emulator's answer to GET_VERSION (emulators/shelf.py FIRMWARE_NAME / FIRMWARE_VERSION)
    assert "firmware: tsc-twin shelf emulator 1.1.0, protocol 1, 20 channels, up to 1000 Hz" in out, out
    assert "protocol version 1" in out and "channels: 20 (" in out
    hz = float(re.search(r"rate: ([\d.]+) Hz by the board's clock", out).group(1))
    assert abs(hz - 200) < 2, out
    assert "errors: 0 bad CRC, 0 malformed, 0 lost" in out
    assert "emulated: UDP multicast group" in out
    assert re.search(r"^verdict\n  ok: nothing differs", out, re.M), out
    # The emulated drives send no heartbeat (0x1017 = 0): doctor asked for one, and set it back, so
    # with --read-only (no write) none is heard and the NMT state goes unsaid.
    assert out.count("(heartbeat asked for)") == 6, out
    print(out, f"[{took:.1f} s]")
    p, _ = run_doctor(zenoh_port, "--no-shelf", "--read-only", "--json")
    assert p.returncode == 0, p.stdout + p.stderr
    assert [n["nmt"] for n in json.loads(p.stdout)["sections"]["drives"]["nodes"]] == [None] * 6


def test_a_node_no_drive_answers_is_named(tmp_path, zenoh_port, start_drives):
    start_drives()
    p, _ = run_doctor(zenoh_port, "--no-shelf", "--json", "--robot", str(robot_copy(tmp_path, r_shoulder_pitch=9)))
    assert p.returncode == 1, p.stdout + p.stderr
    report = json.loads(p.stdout)
    problems = report["problems"]
    assert any(x.startswith("node 9 (r_shoulder_pitch) does not answer") for x in problems), problems
    assert any(x.startswith("node 4 answers but robot 'BHR-6 arms' names no joint") for x in problems), problems
    assert len(problems) == 2, problems
    answered = {n["node"] for n in report["sections"]["drives"]["nodes"] if n["answers"]}
    assert answered == {1, 2, 3, 4, 5, 6}


def test_a_device_type_the_eds_does_not_name_is_named(tmp_path, zenoh_port, start_drives):
    start_drives()
    # The robot config's expectation is its EDS's: a copy that names another CiA 402 device type
    # (0x0004 in the high word instead of 0x0002) than the emulated drives report.
    eds = tmp_path / "other_drive.eds"
    text = EDS.read_text()
    assert "DefaultValue=0x00020192" in text
    eds.write_text(text.replace("DefaultValue=0x00020192", "DefaultValue=0x00040192", 1))
    p, _ = run_doctor(zenoh_port, "--no-shelf", "--robot", str(robot_copy(tmp_path, eds)))
    assert p.returncode == 1, p.stdout + p.stderr
    for j in BHR["joints"]:
        assert (f"- drives: node {j['node_id']} ({j['name']}): device type 0x00020192, the robot config's EDS "
                f"other_drive.eds says 0x00040192") in p.stdout, p.stdout
    assert "not a CiA 402 drive" not in p.stdout


def test_a_device_that_is_not_a_drive_and_a_drive_that_never_boots(tmp_path, zenoh_port, start_drives):
    from emulators import drives
    try:
        drives.build_parser().parse_args(["--nodes", "1", "--device-type", "0x191"])
    except SystemExit:
        pytest.skip("emulators/drives.py has no --nodes / --device-type yet")
    start_drives("--nodes", "1,2,3,5,6", "--device-type", "0x00000191")
    p, _ = run_doctor(zenoh_port, "--no-shelf")
    assert p.returncode == 1, p.stdout + p.stderr
    assert "- drives: node 4 (r_shoulder_pitch) does not answer" in p.stdout, p.stdout
    assert ("- drives: node 2 (l_shoulder_roll): device type 0x00000191 is not a CiA 402 drive (profile 401 = "
            "0x0191; a drive's is 402 = 0x0192)") in p.stdout, p.stdout


def test_nothing_there_fails_within_its_timeouts(tmp_path, zenoh_port):
    """No shelf port, no drives on the bus: every asked-for section says why, and nothing hangs."""
    p, took = run_doctor(zenoh_port, "--shelf-port", str(tmp_path / "no-such-port"), "--sdo-timeout", "0.3", "--json")
    assert p.returncode == 1, p.stdout + p.stderr
    problems = json.loads(p.stdout)["problems"]
    assert any(x.startswith(f"shelf port {tmp_path / 'no-such-port'} does not exist") for x in problems), problems
    silent = [x for x in problems if re.match(r"node \d \(\w+\) does not answer", x)]
    assert len(silent) == 6, problems
    assert took < 20, took
    # and what is left out is neither checked nor failed
    p, _ = run_doctor(zenoh_port, "--no-shelf", "--no-can")
    assert p.returncode == 0 and "left out (--no-can)" in p.stdout, p.stdout + p.stderr


def pty_board(next_chunk, seconds: float) -> str:
    """A pty whose far end writes next_chunk() every 20 ms for `seconds` s, never reading what it is
    sent: a device that is not (quite) a shelf."""
    master, slave = os.openpty()

    def write() -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            os.write(master, next_chunk())
            time.sleep(0.02)

    threading.Thread(target=write, daemon=True).start()
    return os.ttyname(slave)


@pytest.mark.parametrize("chunk, words", [
    (b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\r\n", "text '$GPGGA,123519"),
    # a board of another protocol version: its frames have the sync, and the parser refuses each
    (b"\xaa\x55\x02" + protocol.samples(0, 0, [2048] * 20)[3:],
     "version byte(s) 0x02: a board of another protocol version? (this host speaks 1)"),
], ids=["text", "another-protocol-version"])
def test_a_port_that_is_not_a_shelf_is_named_by_what_it_sent(chunk, words):
    path = pty_board(lambda: chunk, 2.0)
    s = doctor.check_shelf(path, ShelfConfig.load("default"), robot_config.load(), 200, 0.5)
    assert len(s.problems) == 1, s.problems
    assert re.search(rf"^shelf port {path}: \d+ bytes, no valid frame: not a shelf\?", s.problems[0]), s.problems
    assert words in s.problems[0], s.problems


def test_a_board_that_streams_unasked_and_reboots():
    """Valid frames from the first moment (no ACK to anything), 4 per 20 ms by a 200 Hz clock, the
    board's clock and sequence starting again from 0 every 120: both said, and no frame counted lost."""
    sent = [0]

    def frames() -> bytes:
        out = b""
        for _ in range(4):
            i = sent[0] % 120   # from frame 120 on, seq and clock from 0 again: a reboot
            out += protocol.samples(i, 5000 * i, [2048] * 20)
            sent[0] += 1
        return out

    path = pty_board(frames, 3.0)
    s = doctor.check_shelf(path, ShelfConfig.load("default"), robot_config.load(), 200, 1.5)
    assert s.data["gaps"] == 0 and s.data["reboots"] >= 1 and abs(s.data["rate_board_hz"] - 200) < 1, s.data
    assert len(s.problems) == 2, s.problems   # no answer to GET_VERSION is said, and is no fault by itself
    assert s.data["firmware"] is None
    assert any(x.startswith("firmware: the device does not answer GET_VERSION (firmware before tsc-twin shelf "
                            "firmware 1.1.0") for x in s.lines), s.lines
    assert re.match(r"the board's clock restarted \d+ time\(s\) while doctor listened: it rebooted", s.problems[0])
    assert s.problems[1].startswith("the board streams but did not acknowledge SET_RATE and START"), s.problems


def test_firmware_channels_other_than_the_shelf_configs_are_a_mismatch(tmp_path, start_service):
    """The planar board (3 channels) answers GET_VERSION with 3; against shelf config default (20) that is
    named, beside the frames' own width."""
    link = tmp_path / "shelf-link"
    start_service("emulators.shelf", "--link", str(link), "--shelf", "planar", "--demo", "exp1-arc") \
        .wait_for_output("serving on")
    s = doctor.check_shelf(str(link), ShelfConfig.load("default"), robot_config.load(), 200, 0.5)
    assert s.data["firmware"] == {"name": "tsc-twin shelf emulator", "version": "1.1.0", "protocol": 1,
                                  "channels": 3, "max_rate_hz": 1000}, s.data
    assert ("the board's firmware (tsc-twin shelf emulator 1.1.0) says 3 channels, shelf config 'default' has 20"
            in s.problems), s.problems
    s = doctor.check_shelf(str(link), ShelfConfig.load("planar"), robot_config.load(), 200, 0.5)
    assert not any("firmware" in x for x in s.problems), s.problems


def can_link(state: str = "ERROR-ACTIVE", up: bool = True, kind: str = "can", bitrate: int = 1000000) -> dict:
    """One record of `ip -details -statistics -json link show can0`, as iproute2 prints a CAN controller."""
    info = {"info_kind": kind}
    if kind == "can":
        info["info_data"] = {"ctrlmode": ["BERR-REPORTING"], "state": state, "berr_counter": {"tx": 0 if state ==
                             "ERROR-ACTIVE" else 128, "rx": 0}, "restart_ms": 100,
                             "bittiming": {"bitrate": bitrate, "sample_point": "0.875", "tq": 62, "prop_seg": 6,
                                           "phase_seg1": 7, "phase_seg2": 2, "sjw": 1, "brp": 5}, "clock": 80000000}
        info["info_xstats"] = {"restarts": 0, "bus_error": 3, "arbitration_lost": 0, "error_warning": 1,
                               "error_passive": 0, "bus_off": 0}
    return {"ifindex": 4, "ifname": "can0", "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"] if up else ["NOARP", "ECHO"],
            "mtu": 16, "operstate": "UP" if up else "DOWN", "link_type": "can", "linkinfo": info,
            "stats64": {"rx": {"bytes": 800, "packets": 100, "errors": 3, "dropped": 0, "over_errors": 0},
                        "tx": {"bytes": 800, "packets": 100, "errors": 0, "dropped": 0}}}


def test_socketcan_link_state_is_read_from_ip_json():
    lines, problems, data, usable = doctor.socketcan_findings(can_link(), "can0", 1000000)
    assert not problems and usable, problems
    assert "controller state ERROR-ACTIVE, bitrate 1000000 bit/s (sample point 0.875), error counters tx 0 rx 0" \
        in "\n".join(lines), lines
    assert data["bitrate"] == 1000000 and data["xstats"]["bus_error"] == 3
    _, problems, _, usable = doctor.socketcan_findings(can_link("BUS-OFF"), "can0", None)
    assert not usable and problems == ["CAN controller can0 is BUS-OFF: it sends nothing (wiring, termination, "
                                       "or a bitrate no node shares)"]
    _, problems, _, _ = doctor.socketcan_findings(can_link("ERROR-PASSIVE"), "can0", None)
    assert problems and "ERROR-PASSIVE" in problems[0]
    _, problems, _, usable = doctor.socketcan_findings(can_link(up=False), "can0", None)
    assert not usable and problems[0].startswith("CAN interface can0 is down")
    _, problems, _, _ = doctor.socketcan_findings(can_link(bitrate=500000), "can0", 1000000)
    assert problems == ["CAN interface can0 runs at 500000 bit/s, 1000000 expected (--bitrate)"]
    lines, problems, _, usable = doctor.socketcan_findings(can_link(kind="vcan"), "can0", None)
    assert usable and not problems and any("virtual SocketCAN" in x for x in lines)


def test_bad_usage_exits_2(tmp_path):
    from services.tsc.__main__ import build_parser
    (tmp_path / "garbage.eds").write_text("not an EDS\n")
    for argv in (["--can", ",bitrate=1"], ["--seconds", "0"], ["--robot", str(tmp_path / "none.json")],
                 ["--shelf", "no-such-shelf"], ["--robot", str(robot_copy(tmp_path, tmp_path / "garbage.eds"))]):
        args = build_parser().parse_args(["doctor", *argv])
        assert args.func(args) == 2, argv
