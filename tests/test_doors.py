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

from conftest import wait_until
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
    (["--nodes", "2,3,4,5,6"], "drive 1 (l_shoulder_pitch) does not answer SDO: it never booted within 1 s"),
    (["--device-type", "0x191"], "drive 1 (l_shoulder_pitch) is not a CiA 402 drive: its device type 0x1000 is "
                                 "0x00000191 (profile CiA 401), the robot config's tsc_csp_drive.eds says 0x00020192"),
    (["--product-code", "0x403"], "drive 1 (l_shoulder_pitch) is another device: its product code 0x1018:2 is "
                                  "0x00000403, the robot config's tsc_csp_drive.eds says 0x00000402"),
], ids=["never-boots", "device-type", "product-code"])
def test_a_drive_that_is_not_the_configs_stops_bring_up(start_drives, start_service, drives, says):
    start_drives(*drives)
    act = start_service("services.actuator", "--boot-wait", "1")
    assert act.proc.wait(90) == 2, act.output()
    out = act.output()
    assert "Traceback" not in out, out
    *before, line = out.strip().splitlines()
    assert all(ln.startswith("actuator: bringing up 6 drives on ") for ln in before), out   # its start-up line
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


# ---- the shelf's serial port ----------------------------------------------------------------------

class Pty:
    """A pseudo-terminal the test holds: its slave is the service's --port (through a symlink, as the
    emulator's --link is), its master what the 'device' sends."""

    def __init__(self, link: Path):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path, self.link = os.ttyname(self.slave), link
        if link.is_symlink():
            link.unlink()
        link.symlink_to(self.path)

    def send(self, data: bytes) -> None:
        try:
            os.read(self.master, 4096)   # the service's SET_RATE and START: drained, not read
        except BlockingIOError:
            pass
        os.write(self.master, data)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)
        self.master = self.slave = -1


@pytest.fixture
def pty_port(tmp_path):
    made = []

    def make() -> Pty:
        made.append(Pty(tmp_path / "shelf-port"))
        return made[-1]
    yield make
    for p in made:
        p.close()


def shelf_args(tmp_path: Path) -> list[str]:
    return ["--port", str(tmp_path / "shelf-port"), "--calibration-dir", str(tmp_path / "cal"),
            "--demo-dir", str(tmp_path / "demos")]


def shelf_door_line(p) -> str:
    """The shelf's door: its start-up lines (the shelf config; the port opened, for a device that then
    is no shelf), then exactly one line, and exit 2."""
    assert p.proc.wait(60) == 2, p.output()
    out = p.output()
    assert "Traceback" not in out, out
    *before, line = out.strip().splitlines()
    assert all(ln.startswith(("shelf: shelf default (", "shelf: connected to ")) for ln in before), out
    return line


def as_root_without(caps: str, module: str, args: list[str], zenoh_port: int, tmp_path: Path):
    """A service run as root without some capabilities: root's CAP_DAC_OVERRIDE ignores a device's
    mode, CAP_SYS_ADMIN a tty's TIOCEXCL; without them root meets the doors a user meets."""
    from conftest import ServiceProcess
    prefix = ("setpriv", f"--bounding-set={caps}", "--inh-caps=-all")
    return ServiceProcess(module, args, zenoh_port, tmp_path / f"{module}-{caps}.log", prefix=prefix)


def test_a_shelf_port_another_process_holds_is_said_busy(start_service, pty_port, tmp_path):
    port = pty_port()
    fcntl.flock(port.slave, fcntl.LOCK_EX | fcntl.LOCK_NB)   # what pyserial's exclusive open takes
    t0 = time.monotonic()
    line = shelf_door_line(start_service("services.shelf", *shelf_args(tmp_path)))
    assert line.startswith(f"shelf: {tmp_path / 'shelf-port'} is busy: another process holds it ("), line
    assert line.endswith(f"(`fuser -v {tmp_path / 'shelf-port'}` names it: another shelf service, "
                         f"`services.shelf calibrate`, a terminal program or ModemManager; stop it)"), line
    assert time.monotonic() - t0 < 45


def shelf_door_line_without(caps: str, tmp_path, zenoh_port) -> str:
    """The shelf service's one door line, run as root without the capabilities `caps`."""
    p = as_root_without(caps, "services.shelf", shelf_args(tmp_path), zenoh_port, tmp_path)
    try:
        return shelf_door_line(p)
    finally:
        p.stop()


def test_a_shelf_port_opened_exclusively_is_said_busy(pty_port, tmp_path, zenoh_port):
    port = pty_port()
    fcntl.ioctl(port.slave, termios.TIOCEXCL)   # a terminal program's exclusive mode: EBUSY for others
    line = shelf_door_line_without("-sys_admin", tmp_path, zenoh_port)
    assert line.startswith(f"shelf: {tmp_path / 'shelf-port'} is busy: another process holds it ("), line
    assert "Device or resource busy" in line, line


def test_a_shelf_port_without_permission_names_dialout(pty_port, tmp_path, zenoh_port):
    port = pty_port()
    os.chmod(port.path, 0)
    line = shelf_door_line_without("-dac_override,-dac_read_search", tmp_path, zenoh_port)
    assert line.startswith(f"shelf: no permission to open {tmp_path / 'shelf-port'} ("), line
    assert "Permission denied" in line and "`sudo usermod -aG dialout $USER`, then log in again" in line, line


NMEA = b"$GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,*76\r\n"


def feed(port: Pty, data: bytes, until, every_s: float = 0.05) -> None:
    while not until():
        port.send(data)
        time.sleep(every_s)


def test_a_device_that_is_not_a_shelf_is_named_at_start_up(start_service, pty_port, tmp_path):
    port = pty_port()
    p = start_service("services.shelf", *shelf_args(tmp_path))
    give_up = time.monotonic() + 60
    feed(port, NMEA, lambda: p.proc.poll() is not None or time.monotonic() > give_up)
    line = shelf_door_line(p)
    assert line.startswith(f"shelf: the device on {tmp_path / 'shelf-port'} does not speak the shelf protocol ("), line
    assert "not one intact frame" in line and "it sends text like '$GPGGA,092750.000" in line, line
    assert line.endswith("a UART bridge needs the firmware's --baud, 921600 now)"), line


def test_noise_after_a_shelf_is_said_and_the_service_reads_on(start_service, pty_port, tmp_path, bus):
    """Run time: a shelf was there, then only noise (another device at the path, a broken cable):
    said once, in the log and the status, counted; the service keeps reading, and takes the shelf
    back when its frames return."""
    from schemas import topics
    from services.shelf import protocol
    from twin.shelf_model import ShelfConfig
    statuses = []
    bus.subscribe(topics.SHELF_STATUS, lambda m, _: statuses.append(m))
    n = ShelfConfig.load("default").n_channels
    seq = iter(range(1 << 30))

    def frames():
        k = next(seq)
        return protocol.encode(protocol.SAMPLES, k, k * 5000, [2048] * n)

    port = pty_port()
    p = start_service("services.shelf", *shelf_args(tmp_path))
    t_end = time.monotonic() + 90
    feed(port, b"", lambda: "connected to" in p.output() or time.monotonic() > t_end)
    feed(port, b"", lambda: bool(statuses) and statuses[-1].frames_good > 20 or time.monotonic() > t_end or
         port.send(frames()))
    noise = random.Random(7).randbytes(40)
    feed(port, noise, lambda: "does not speak the shelf protocol" in p.output() or time.monotonic() > t_end
         or p.proc.poll() is not None)
    assert p.proc.poll() is None, p.output()   # a run-time problem: said, not fatal
    said = [ln for ln in p.output().splitlines() if "does not speak the shelf protocol" in ln]
    assert len(said) == 1 and "not one intact frame" in said[0] and "it sends bytes like" in said[0], p.output()
    feed(port, b"", lambda: any("does not speak" in s.last_error for s in statuses) or time.monotonic() > t_end)
    good = statuses[-1].frames_good
    feed(port, b"", lambda: statuses[-1].frames_good > good + 20 or time.monotonic() > t_end or port.send(frames()))
    assert statuses[-1].frames_good > good + 20 and statuses[-1].frames_bad_crc + statuses[-1].bytes_skipped > 0
    assert "Traceback" not in p.output()
    assert p.stop() == 0


def test_a_port_busy_after_the_shelf_was_there_is_said_and_retried(start_service, pty_port, tmp_path):
    """Reconnecting is kept: once the shelf has connected, a port that comes back busy is said once and
    retried, as a vanished one is; freed, it connects again."""
    first = pty_port()
    p = start_service("services.shelf", *shelf_args(tmp_path))
    p.wait_for_output("shelf: connected to", timeout=90)
    first.close()                    # unplugged ...
    pty_port_made = pty_port()       # ... and back, held by another process
    fcntl.flock(pty_port_made.slave, fcntl.LOCK_EX | fcntl.LOCK_NB)
    p.wait_for_output(f"shelf: {tmp_path / 'shelf-port'} is busy: another process holds it", timeout=60)
    time.sleep(2 * 2.0 + 1)          # past the start-up grace and two backoffs: still up, said once
    assert p.proc.poll() is None, p.output()
    assert p.output().count("is busy: another process holds it") == 1, p.output()
    assert p.output().rstrip().endswith("stop it); retrying"), p.output()
    fcntl.flock(pty_port_made.slave, fcntl.LOCK_UN)
    wait_until(lambda: p.output().count("shelf: connected to") == 2, 60, "the shelf connected again")
    assert "Traceback" not in p.output()
    assert p.stop() == 0
