"""The reference clock by hand, and a host's offset to it (services/clock.py has the method).

    python -m services.launch.clock measure [--count N]   # this host against the reference, like `chronyc tracking`
    python -m services.launch.clock serve                 # answer as the reference: services run without the conductor

`make up` needs neither: its conductor is the reference, and every service across hosts measures
itself. `serve` joins as the conductor's identity (`launch`), the one the access control lets answer
tsc/clock/sync; `measure` as a person at a console (`operator`, or --identity).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from schemas import topics
from services import clock
from services.bus import Bus, add_bus_args, config_from_args, setup_logging


def main(args: argparse.Namespace) -> int:
    setup_logging("clock", args.verbose)
    if args.command == "measure":
        os.environ[clock.ENV_SYNC] = "on"   # even on loopback: measuring is what was asked
    name = "launch" if args.command == "serve" else (args.identity or "operator")
    with Bus.open(name, config_from_args(args)) as bus:
        if args.command == "serve":
            clock.become_reference(bus)
            bus.serve(topics.CLOCK_SYNC, clock.answer)
            print(f"clock: the reference clock of {clock.host_name()}, answering {topics.CLOCK_SYNC}", flush=True)
            bus.install_signal_handlers()
            bus.wait_for_shutdown()
            return 0
        c = clock.CLOCK
        for k in range(args.count):
            deadline = time.monotonic() + clock.PERIOD_S + clock.BURST * clock.EXCHANGE_TIMEOUT_S
            while c.bursts + c.unanswered // clock.BURST <= k and time.monotonic() < deadline:
                time.sleep(0.05)
            print(f"clock: {c.describe()}", flush=True)
        return 0 if c.estimate is not None else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.launch.clock", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("measure", help="measure this host's offset to the reference, a burst at a time, and print it")
    sub.add_parser("serve", help="answer as the reference clock (what the conductor does), until Ctrl-C")
    for c in sub.choices.values():
        add_bus_args(c)
        c.add_argument("-v", "--verbose", action="store_true")
    sub.choices["measure"].add_argument("--count", type=int, default=3, help="bursts to print (default %(default)s)")
    return p


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
