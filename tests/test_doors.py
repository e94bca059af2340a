"""A clear error at every door (#33): a door that cannot open says ONE line, its cause and its fix, and
exits 2, with no Python traceback. Real processes, as a person meets them: the actuator and the drive
emulator on a CAN bus they cannot open, drives that are not the robot config's, the shelf service on a
serial port that is busy, forbidden or not a shelf, and a file that is not an MCAP given to tsc info,
replay and the offline viewer. What this host cannot make real (no SocketCAN here, a bus-off) is
tested on the helper that words it."""
from __future__ import annotations

import ctypes.util
import errno
import fcntl
import os
import random
import socket
import subprocess
import sys
import termios
import time
import tty
from pathlib import Path

import can
import pytest

from services import canbus
from twin import recording

ROOT = Path(__file__).resolve().parent.parent


def only_line(p) -> str:
    """What a service that stopped at a door said: exactly one line, and no traceback."""
    out = p.output()
    assert "Traceback" not in out, out
    lines = out.strip().splitlines()
    assert len(lines) == 1, out
    return lines[0]


def has_socketcan() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (OSError, AttributeError):
        return False


# ---- CAN: the bus the actuator and the drives open ------------------------------------------------

def can_doors():
    doors = [("pcann:PCAN_USBBUS1", "python-can has no interface 'pcann' (did you mean pcan"),
             ("gs_usb:0", "python-can's gs_usb interface needs a Python package that is not installed"),
             ("socketcand:can0", "python-can's socketcand interface does not take these arguments")]
    if not ctypes.util.find_library("pcanbasic"):
        doors.append(("pcan:PCAN_USBBUS1", "the PEAK PCAN-Basic library (libpcanbasic) is not installed (install "))
    if not ctypes.util.find_library("canlib"):
        doors.append(("kvaser:0", "the Kvaser CANlib library (libcanlib.so) is not installed (install "))
    if has_socketcan():   # a host with SocketCAN: an interface that is not there
        doors.append(("socketcan:tscnone0", "this host has no CAN interface 'tscnone0' (`ip -details link show"))
    else:                 # this one (a container without AF_CAN): SocketCAN itself is missing
        doors.append(("socketcan:can0", "this host's kernel offers no SocketCAN (AF_CAN"))
    return doors


@pytest.mark.parametrize("spec,says", can_doors(), ids=[d[0] for d in can_doors()])
@pytest.mark.parametrize("who", ["actuator", "emulators.drives"])
def test_a_can_bus_that_cannot_open_says_why_and_the_fix(start_service, who, spec, says):
    module = "services.actuator" if who == "actuator" else who
    p = start_service(module, "--can", spec)
    assert p.proc.wait(60) == 2, p.output()
    line = only_line(p)
    assert line.startswith(f"{who}: cannot open CAN bus {spec}: {says}"), line
    assert line.endswith(")"), line   # the fix, in brackets, closes it


@pytest.mark.parametrize("error,says", [
    (OSError(errno.ENODEV, "No such device"), "this host has no CAN interface 'can0' (`ip -details link show type can`"),
    (OSError(errno.ENETDOWN, "Network is down"), "CAN interface 'can0' is down (`ip link set can0 up type can"),
    (PermissionError(errno.EACCES, "Permission denied"), "no permission ([Errno 13] Permission denied) (the device needs"),
    (OSError(errno.EBUSY, "Device or resource busy"), "the adapter is busy"),
])
def test_socketcan_doors_this_host_cannot_open_are_worded(error, says):
    """No vcan or AF_CAN in this container: python-can's own errors for them, worded by the helper."""
    assert canbus.why_not_open(canbus.parse_can("socketcan:can0"), error).startswith(says)


def test_a_bus_that_refuses_frames_at_bring_up_is_named():
    """Bus-off (or no node acknowledging) shows when the first frame goes out: python-can's socketcan
    raises CanOperationError with ENOBUFS or ENETDOWN. No SocketCAN here: a bus that raises what it would."""
    from services.actuator.master import BringUpError, DriveMaster, FrameTap
    from twin import robot_config

    class BusOff(can.BusABC):
        def __init__(self, code):
            super().__init__(channel="can0")
            self.code = code

        def send(self, msg, timeout=None):
            raise can.CanOperationError(f"Failed to transmit: {os.strerror(self.code)}", self.code)

        def _recv_internal(self, timeout):
            time.sleep(timeout or 0.01)
            return None, False

    for code, says in ((errno.ENOBUFS, "the CAN bus refuses frames (Failed to transmit: No buffer space available"),
                       (errno.ENETDOWN, "the CAN interface is down (Failed to transmit: Network is down")):
        bus = BusOff(code)
        master = DriveMaster(robot_config.load(), bus, FrameTap())
        try:
            with pytest.raises(BringUpError) as e:
                master.configure()
            assert str(e.value).startswith(says), e.value
            assert "bus-off" in str(e.value) and str(e.value).endswith(")")
        finally:
            master.network.disconnect()
            bus.shutdown()


# ---- the drives at bring-up ------------------------------------------------------------------------

@pytest.mark.parametrize("drives,says", [
    (["--nodes", "2,3,4,5,6"], "drive 1 (l_shoulder_pitch) never booted: no answer to SDO within 1 s"),
    (["--device-type", "0x191"], "drive 1 (l_shoulder_pitch) is not a CiA 402 drive: its device type 0x1000 is "
                                 "0x00000191 (profile CiA 401), the robot config's tsc_csp_drive.eds says 0x00020192"),
    (["--product-code", "0x403"], "drive 1 (l_shoulder_pitch) is another device: its product code 0x1018:2 is "
                                  "0x00000403, the robot config's tsc_csp_drive.eds says 0x00000402"),
], ids=["never-boots", "device-type", "product-code"])
def test_a_drive_that_is_not_the_configs_stops_bring_up(start_drives, start_service, drives, says):
    start_drives(*drives)
    act = start_service("services.actuator", "--boot-wait", "1")
    assert act.proc.wait(90) == 2, act.output()
    line = only_line(act)
    assert line.startswith(f"actuator: bring-up failed: {says}"), line
    assert line.endswith(("or give this drive its own EDS)", "slow boot: --boot-wait)")), line


def test_the_drive_emulator_help_names_the_drives_it_can_play():
    out = subprocess.run([sys.executable, "-m", "emulators.drives", "--help"], cwd=ROOT, capture_output=True,
                         text=True, env={"PYTHONPATH": str(ROOT)}, timeout=30).stdout
    assert all(flag in out for flag in ("--nodes", "--device-type", "--product-code")), out


# ---- a file that is not an MCAP -------------------------------------------------------------------

def random_bytes(path: Path) -> Path:
    data = random.Random(33).randbytes(100)
    assert not recording.MAGIC.startswith(data[:1])   # not by chance the start of a recording
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("who,module,args", [
    ("tsc info", "services.tsc", ["info"]),
    ("tsc verify", "services.tsc", ["verify"]),
    ("replay", "services.replay", []),
    ("replay", "services.replay", ["--info"]),
    ("viewer", "services.viewer", ["--model", "none", "--save", "{out}", "--mcap"]),
], ids=["tsc-info", "tsc-verify", "replay", "replay-info", "viewer"])
def test_a_file_that_is_not_an_mcap_is_said_so(start_service, tmp_path, who, module, args):
    bad, out = random_bytes(tmp_path / "noise.mcap"), tmp_path / "out.rrd"
    args = [a.format(out=out) for a in args]
    p = start_service(module, *(args[:1] + [str(bad)] + args[1:] if who != "viewer" else args + [str(bad)]))
    assert p.proc.wait(60) == 2, p.output()
    line = only_line(p)
    assert line.startswith(f"{who}: {bad}: not an MCAP file (it begins with "), line
    assert line.endswith("an MCAP file begins with 89 4d 43 41 50 30 0d 0a)"), line
    assert not out.exists()   # the viewer opened no output for it


def test_a_recording_cut_short_is_still_a_recording_and_a_pipe_of_noise_is_not(tmp_path):
    """Not an MCAP is told by the first bytes only: a recording cut inside its magic (or empty: killed
    before its first flush) still reads as cut off, with nothing in it; a pipe is checked as it is read."""
    for cut in (b"", recording.MAGIC[:5]):
        (tmp_path / "cut.mcap").write_bytes(cut)
        recording.check_mcap(tmp_path / "cut.mcap")
        stats = recording.scan(tmp_path / "cut.mcap")
        assert not stats.complete and stats.messages == 0 and "inside MCAP's magic" in stats.error
    fifo = tmp_path / "noise.fifo"
    os.mkfifo(fifo)
    recording.check_mcap(fifo)   # a pipe is not peeked at: its bytes are read once
    writer = subprocess.Popen([sys.executable, "-c", f"open({str(fifo)!r}, 'wb').write(b'PK\\x03\\x04' + bytes(96))"])
    try:
        with pytest.raises(recording.NotMcapError, match=r"noise.fifo: not an MCAP file \(a zip archive; "):
            recording.scan(fifo)
    finally:
        writer.wait(10)
