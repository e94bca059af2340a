"""Operator console: engage or release the e-stop, as a person at a console.

    python -m services.operator estop --reason "hand in the cell"
    python -m services.operator release --reason "cell clear"      # operators only

Anyone authenticated may stop the drives (tsc/actuator/estop); only the `operator` identity may
release them (tsc/actuator/release): with TLS on (--tls DIR), the access control generated from
the registry drops a release from any other identity where it arrives. It sends once the actuator's
status is heard (so the actuator itself is reached), repeats a stop each second until confirmed, and
exits 0 once the status confirms it (drives stopped, or re-enabling), 1 when no actuator is heard or
none confirms within --wait.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, add_bus_args, config_from_args, setup_logging

RESEND_S = 1.0   # an unconfirmed stop is sent again this often


def main(args: argparse.Namespace) -> int:
    setup_logging("operator")
    key, msg = ((topics.ESTOP, tsc.EStop(engage=True, reason=args.reason)) if args.command == "estop"
                else (topics.ESTOP_RELEASE, tsc.EStopRelease(reason=args.reason)))
    engage = args.command == "estop"
    with Bus.open("operator", config_from_args(args)) as bus:
        heard, confirmed, sent = threading.Event(), threading.Event(), threading.Event()

        def on_status(st, meta):
            heard.set()
            # Only a status sent after ours counts: the one before may already say what we ask for.
            if sent.is_set() and st.estop == engage:
                confirmed.set()
        bus.subscribe(topics.ACTUATOR_STATUS, on_status)
        pub = bus.publisher(key)
        deadline = time.monotonic() + args.wait
        # A matched publisher is not proof that the actuator hears us: the audit subscribes to these
        # keys too, and a console that met the audit first matched before its link to the actuator
        # was up (its stop then reached only the audit). The actuator's own status (2 Hz) is: it
        # comes over that link, after the actuator's subscriptions.
        if not heard.wait(args.wait):
            print(f"operator: no status from the actuator on {topics.ACTUATOR_STATUS} within {args.wait:g} s "
                  f"(is the actuator up, and this console on its bus?)", file=sys.stderr)
            return 1
        # A stop is sent again each RESEND_S until the status confirms it (a second one changes
        # nothing); a release once: a refused one is then counted once, as the audit says.
        while True:
            pub.put(msg)
            if not sent.is_set():
                sent.set()
                print(f"operator: {args.command} sent on {key}: {args.reason}", flush=True)
            left = max(0.0, deadline - time.monotonic())
            if confirmed.wait(min(left, RESEND_S) if engage else left):
                break
            if time.monotonic() >= deadline:
                # The actuator's status says whether it took effect: a release from an identity
                # without the right shows here as no confirmation.
                print(f"operator: the actuator's status did not confirm the {args.command} within "
                      f"{args.wait:g} s", file=sys.stderr)
                return 1
        print(f"operator: the actuator confirms: {'drives stopped' if engage else 'e-stop released'}", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.operator", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=["estop", "release"], help="stop the drives, or release a stop")
    p.add_argument("--reason", default="operator console", help="said in the actuator's status and the log")
    p.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the actuator (default %(default)s)")
    add_bus_args(p)
    return p


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
