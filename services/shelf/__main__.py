"""Shelf acquisition service: STM32 serial link -> calibrated, Kalman-filtered joint angles.

    python -m services.shelf --port /tmp/tsc-shelf-7447          # the service
    python -m services.shelf take start steer1                   # take control, over the bus
    python -m services.shelf take stop
    python -m services.shelf calibrate --port /tmp/tsc-shelf-7447 # zero pose: arms drooping, still

The service opens --port with pyserial (it may not exist yet, and may vanish and come back:
it retries with backoff), sends SET_RATE and START, and decodes frames (PROTOCOL.md). Each
intact frame is published as raw counts (tsc/shelf/raw) and, through the shelf config and the
calibration (twin.shelf_model), as robot joint angles in radians, Kalman-filtered, with
velocities (tsc/shelf/joints, foxglove.JointStates; its timestamp equals the raw frame's
host_time). A reading of a worn track or outside the joint's range is rejected and counted; the
filter coasts over it. tsc/shelf/status reports the link at 1 Hz and on every change.

A take (queryable tsc/shelf/take, or --take for unattended capture) records the filtered
angles; at STOP it is saved as a twin.demo Demonstration (recordings/demos/<name>.demo.pb, with
the calibration and filter settings inside) and announced once on tsc/demo/<name>.

Rooms: services/shelf/service.py (the service's state and its reader loop), take.py and
calibrate.py (the two subcommands); this module only parses and wires them.
"""
from __future__ import annotations

import argparse
import sys
import threading

from schemas import topics
from services.bus import Bus, add_bus_args, config_from_args, setup_logging
from services.shelf import calibrate, protocol, take
from services.shelf.kalman import FilterConfig
from services.shelf.service import Acquisition, ShelfDoorError, ShelfService, ShelfServiceConfig
from twin.demo import DEMO_DIR
from twin.shelf_model import CALIBRATION_DIR


def serve(args: argparse.Namespace) -> int:
    """The acquisition service, until SIGINT/SIGTERM; a take still running then is saved."""
    setup_logging("shelf", args.verbose)
    if not args.port:
        print("the service needs --port PATH (serial device or the emulator's --link)", file=sys.stderr)
        return 2
    if not 1 <= args.rate <= protocol.MAX_RATE_HZ:
        print(f"--rate must be 1..{protocol.MAX_RATE_HZ} Hz", file=sys.stderr)
        return 2
    cfg = ShelfServiceConfig(port=args.port, shelf=args.shelf, calibration_dir=args.calibration_dir,
                             rate_hz=args.rate, baud=args.baud, demo_dir=args.demo_dir, max_take_s=args.max_take,
                             backoff_first_s=args.retry_first)
    fcfg = FilterConfig(accel_std_deg_s2=args.accel_std, meas_std_deg=args.meas_std)
    with Bus.open("shelf", config_from_args(args)) as bus:
        shutdown = bus.install_signal_handlers()
        svc = ShelfService(bus, cfg, fcfg)
        print(f"shelf: shelf {svc.shelf.shelf_id} ({len(svc.names)} joints from {svc.shelf.n_channels} channels), "
              f"calibration: {svc.cal.method}", flush=True)
        bus.serve(topics.SHELF_TAKE, svc.handle_take)

        def status_loop() -> None:
            while not shutdown.wait(cfg.status_period_s):
                svc.publish_status()

        threading.Thread(target=status_loop, name="shelf-status", daemon=True).start()
        if args.take:
            threading.Thread(target=unattended_take, args=(svc, shutdown, args), name="shelf-take",
                             daemon=True).start()
        try:
            Acquisition(svc, shutdown).run()
        except ShelfDoorError as e:   # busy, forbidden or not a shelf at start-up: one line, exit 2
            svc.publish_status()
            print(f"shelf: {e}", file=sys.stderr, flush=True)
            return 2
        # Shutting down, the take endpoint still answers: a STOP for this take arriving now gets
        # the same "saved" reply (stop_take is idempotent for the take just saved).
        if svc.take is not None:
            print(f"shelf: {svc.stop_take().message}", flush=True)
        svc.publish_status()
    print("shelf: stopped", flush=True)
    return 0


def unattended_take(svc: ShelfService, shutdown: threading.Event, args: argparse.Namespace) -> None:
    """--take NAME: start it --take-after s after the first connection, stop it --take-duration s later."""
    while not svc.connected_once.wait(0.1):
        if shutdown.is_set():
            return
    if shutdown.wait(args.take_after):
        return
    print(f"shelf: {svc.start_take(args.take).message}", flush=True)
    if not shutdown.wait(args.take_duration):
        print(f"shelf: {svc.stop_take(args.take).message}", flush=True)


def shelf_args(p: argparse.ArgumentParser, port_required: bool) -> None:
    g = p.add_argument_group("shelf")
    g.add_argument("--port", required=port_required, metavar="PATH",
                   help="serial device of the STM32 board, or the emulator's --link path")
    g.add_argument("--shelf", default="default",
                   help="shelf config id (twin/shelves/<id>.json) or a JSON path (default %(default)s)")
    g.add_argument("--calibration-dir", default=str(CALIBRATION_DIR),
                   help="where <shelf id>.json calibrations live (default %(default)s); nominal if missing")
    g.add_argument("--rate", type=int, default=protocol.DEFAULT_RATE_HZ,
                   help="sample rate to request, Hz, 1..1000 (default %(default)s)")
    g.add_argument("--baud", type=int, default=921600, help="baud rate of a real UART bridge (default %(default)s)")
    g.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.shelf", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    shelf_args(ap, port_required=False)  # required for the service; checked in serve()
    g = ap.add_argument_group("link")
    g.add_argument("--retry-first", type=float, default=ShelfServiceConfig.backoff_first_s, metavar="S",
                   help="first retry delay when the port is missing or failed, doubling to 2 s (default %(default)s)")
    g = ap.add_argument_group("Kalman filter (constant velocity per joint)")
    g.add_argument("--accel-std", type=float, default=FilterConfig.accel_std_deg_s2,
                   help="process noise: joint acceleration std, deg/s^2 (default %(default)s)")
    g.add_argument("--meas-std", type=float, default=FilterConfig.meas_std_deg,
                   help="measurement noise std, deg (default %(default)s)")
    g = ap.add_argument_group("takes")
    g.add_argument("--demo-dir", default=str(DEMO_DIR), help="where takes are saved (default %(default)s)")
    g.add_argument("--max-take", type=float, default=600.0, metavar="S",
                   help="stop and save any take that reaches S seconds (default %(default)s)")
    g.add_argument("--take", metavar="NAME", help="unattended capture: record a take of this name")
    g.add_argument("--take-after", type=float, default=1.0, metavar="S",
                   help="start it S seconds after the shelf first connects (default %(default)s)")
    g.add_argument("--take-duration", type=float, default=5.0, metavar="S",
                   help="stop and save it after S seconds (default %(default)s)")
    add_bus_args(ap)
    ap.set_defaults(run=serve)

    sub = ap.add_subparsers(dest="command", metavar="{take,calibrate}",
                            description="without a subcommand the service runs (needs --port)")
    tp = sub.add_parser("take", help="start, stop or query a take of the running service",
                        description="Start, stop or query a demonstration take of the running service.")
    take.add_args(tp)
    tp.set_defaults(run=take.main)
    cp = sub.add_parser("calibrate", help="capture the zero pose and write the calibration (service stopped)",
                        description=calibrate.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    shelf_args(cp, port_required=True)
    calibrate.add_args(cp)
    add_bus_args(cp)  # accepted for symmetry with the service; calibrate does not use the bus
    cp.set_defaults(run=calibrate.main)
    return ap


def main(args: argparse.Namespace) -> int:
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
