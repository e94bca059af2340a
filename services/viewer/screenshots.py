"""Pictures of a run in the real Rerun viewer: one PNG per tab of tsc-twin's layout.

    python -m services.viewer.screenshots RUN.rrd --out docs/img        # a viewer recording
    python -m services.viewer.screenshots RUN.mcap --out docs/img       # a bus recording: drawn first
    make screenshots FILE=recordings/<run>.mcap                          # the same, into docs/img

The native viewer runs headless (`rerun` on Mesa's software Vulkan, `apt-get install
mesa-vulkan-drivers`) and is driven by the SDK's viewer client (`rerun.experimental.ViewerClient`):
open the recording, put the time cursor at the end of `wall_time` (every panel shows the run's last
word), and for each shot send the layout with that shot's tabs in front (`make_blueprint(active=...)`)
and save the viewer's picture. Each shot pairs a plot tab with the 3D view and status panel that
explain it (`SHOTS`). Without a Vulkan driver it says so and exits 2.
"""
from __future__ import annotations

import argparse
import glob
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from services.bus import free_port
from services.viewer import blueprint as bp

ROOT = Path(__file__).resolve().parents[2]
# file stem -> (3D tab, status tab, plot tab)
# Every tab of every group is in at least one shot: each status panel once, the plot and 3D tabs in turn.
SHOTS = {
    "joints": (bp.THREE_D_TABS[0], "key", bp.PLOT_TABS[0]),
    "task": (bp.THREE_D_TABS[2], "twin", bp.PLOT_TABS[1]),
    "rewards": (bp.THREE_D_TABS[0], "run", bp.PLOT_TABS[2]),
    "devices": (bp.THREE_D_TABS[1], "actuator", bp.PLOT_TABS[3]),
    "plan": (bp.THREE_D_TABS[2], "gate", bp.PLOT_TABS[4]),
    "shelf": (bp.THREE_D_TABS[0], "shelf", bp.PLOT_TABS[0]),
    "sim": (bp.THREE_D_TABS[2], "sim", bp.PLOT_TABS[1]),
    "recorder": (bp.THREE_D_TABS[1], "recorder", bp.PLOT_TABS[3]),
    "viewer": (bp.THREE_D_TABS[0], "viewer", bp.PLOT_TABS[2]),
    "logs": (bp.THREE_D_TABS[1], "logs", bp.PLOT_TABS[4]),
}
SETTLE_S = 2.0   # the software rasterizer needs a few frames after a layout change


def vulkan_drivers() -> list[str]:
    return glob.glob("/usr/share/vulkan/icd.d/*.json") + glob.glob("/etc/vulkan/icd.d/*.json")



def rrd_of(path: Path, work: Path) -> Path:
    """The viewer recording of `path`: itself, or an MCAP drawn offline by the viewer first."""
    if path.suffix == ".rrd":
        return path
    out = work / f"{path.stem}.rrd"
    p = subprocess.run([sys.executable, "-m", "services.viewer", "--mcap", str(path), "--save", str(out)],
                       cwd=ROOT, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"screenshots: the viewer could not draw {path}: {(p.stdout + p.stderr)[-2000:]}")
    return out


def main(args: argparse.Namespace) -> int:
    import rerun as rr
    from rerun.experimental import ViewerClient

    src = Path(args.file)
    if not src.exists():
        print(f"screenshots: no such file {src}", file=sys.stderr)
        return 2
    if not vulkan_drivers():
        print("screenshots: no Vulkan driver for the headless viewer; install one "
              "(apt-get install mesa-vulkan-drivers)", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    width, height = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory(prefix="tsc-shots-") as tmp:
        work = Path(tmp)
        rrd = rrd_of(src, work)
        # The viewer's settings and caches stay out of the user's home.
        for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
            os.environ.setdefault(var, str(work / "xdg"))
        os.environ.setdefault("XDG_RUNTIME_DIR", str(work))
        port = free_port()
        viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True,
                                    executable_path=str(Path(sys.executable).with_name("rerun")))
        try:
            viewer.open(str(rrd))
            state = viewer.get_state()
            recording = next(r for r in state.recordings if r.store_id == state.active_recording)
            app_id, recording_id = (dict(kv.split("=", 1) for kv in recording.location.split("?", 1)[1].split("&"))[k]
                                    for k in ("app_id", "recording_id"))
            wall = next(t for t in recording.timelines if t.name == "wall_time")
            # A stream of the same application and recording carries each layout to the viewer.
            stream = rr.RecordingStream(app_id, recording_id=recording_id, send_properties=False)
            stream.connect_grpc(f"rerun+http://127.0.0.1:{port}/proxy")
            # the joints the recording's own layout plots (the viewer sends one per joint set it met)
            joints = [v.origin.removeprefix("/plots/joint/") for v in state.views
                      if v.origin.startswith("/plots/joint/")] or list(bp.BHR_JOINTS)
            joints.sort(key=lambda j: (list(bp.BHR_JOINTS) + [j]).index(j))
            fingertip = any(v.origin == bp.FINGERTIP for v in state.views)
            clocks = any(v.origin == bp.CLOCK_OFFSET for v in state.views)
            for stem, active in ((k, SHOTS[k]) for k in (args.only or SHOTS)):
                stream.send_blueprint(bp.make_blueprint(joints, fingertip=fingertip, active=active, side_panels=False,
                                                        clocks=clocks),
                                      make_active=True)
                time.sleep(0.5)
                viewer.set_time("wall_time", timestamp=np.datetime64(wall.end, "ns"), play_state="paused")
                time.sleep(SETTLE_S)
                png = out / f"{stem}.png"
                png.write_bytes(viewer.take_screenshot(max_size=max(width, height)))
                print(f"screenshots: {png} ({', '.join(active)})", flush=True)
            stream.flush()
        finally:
            viewer.quit()
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.viewer.screenshots", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", help="a viewer recording (.rrd) or a bus recording (.mcap)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"), help="where the PNGs go (default %(default)s)")
    ap.add_argument("--only", nargs="+", choices=sorted(SHOTS), metavar="SHOT",
                    help=f"these shots only (default all: {', '.join(SHOTS)})")
    ap.add_argument("--size", default="1600x900", help="largest side of each picture, WxH (default %(default)s)")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
