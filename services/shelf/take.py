"""`python -m services.shelf take start NAME | stop [NAME] | status`: take control over the bus."""
from __future__ import annotations

import argparse
import sys

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, add_bus_args, config_from_args, setup_logging

COMMANDS = {"start": tsc.TakeRequest.START, "stop": tsc.TakeRequest.STOP, "status": tsc.TakeRequest.STATUS}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=sorted(COMMANDS), help="what to do")
    p.add_argument("name", nargs="?", help="take name (needed for start; stop checks it if given)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the service (default %(default)s)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_bus_args(p)


def call(bus: Bus, req: tsc.TakeRequest, timeout: float) -> tsc.TakeReply:
    """The service's reply, retried until `timeout` s while nobody has answered (Bus.call_until)."""
    return bus.call_until(topics.SHELF_TAKE, req, timeout)


def main(args: argparse.Namespace) -> int:
    """0: the service did it; 1: it refused (message printed); 2: no service answered."""
    setup_logging("shelf-take", args.verbose)
    if args.action == "start" and not args.name:
        print("take start needs a NAME", file=sys.stderr)
        return 2
    req = tsc.TakeRequest(command=COMMANDS[args.action], name=args.name or "")
    with Bus.open("shelf-take-cli", config_from_args(args)) as bus:
        try:
            reply = call(bus, req, args.timeout)
        except TimeoutError:
            print(f"take {args.action}: no shelf service answered on {topics.SHELF_TAKE} "
                  f"within {args.timeout} s", file=sys.stderr)
            return 2
        except RuntimeError as e:  # the service's own error reply
            print(f"take {args.action}: the shelf service failed: {e}", file=sys.stderr)
            return 2
    print(f"take {args.action}: {'ok' if reply.ok else 'refused'}: {reply.message}"
          + (f" ({reply.samples} samples, {reply.path})" if reply.path else ""))
    return 0 if reply.ok else 1
