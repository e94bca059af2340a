"""Router: a zenoh router for one site, so a site's services reach another's through one door.

    python -m services.router --listen tls/0.0.0.0:7447 --tls certs          # the site's router
    python -m services.router --listen tls/0.0.0.0:7447 --connect tls/10.0.1.1:7447 --tls certs

The site's services join it as zenoh clients (a --zenoh-config file with `mode: "client"` and the
router's endpoint; their --tls still gives their identity and the rules). The router holds the
identity `router` (schemas/topics.py FORWARDERS) and checks every client's messages against the
registry's rules on arrival, as every peer does. Behind it, a node sees the router's certificate on
whatever it forwards, so the rules let the router through: a router is trusted with the link, not
with approvals. The actuator believes a plan's approval only by the twin's signature
(services/signing.py), so a router that forwards a forgery, or forges one itself, moves nothing.

Refused TLS handshakes (no certificate, another CA, plain TCP) are said on stdout, as every service's
are. Without --tls it routes plain TCP with no rules: for one machine, never for a site.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import zenoh

from schemas import topics
from services import security
from services.bus import Bus

IDENTITY = topics.FORWARDERS[0]


def router_config(listen: list[str], connect: list[str], tls_dir: Path | None,
                  identity: str = IDENTITY) -> zenoh.Config:
    """Router mode, no scouting, the identity's TLS and the registry's rules (raises IdentityError)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    if tls_dir is not None:
        security.check_identity(tls_dir, identity)
        conf.insert_json5("transport/link/tls", json.dumps(security.tls_config(tls_dir, identity)))
        conf.insert_json5("transport/link/protocols", '["tls"]')
        conf.insert_json5("access_control", json.dumps(security.access_control()))
    return conf


def main(args: argparse.Namespace) -> int:
    tls = Path(args.tls) if args.tls else None
    listen = args.listen or [f"{'tls' if tls else 'tcp'}/127.0.0.1:{args.zenoh_port}"]
    try:
        conf = router_config(listen, args.connect, tls, args.identity)
    except security.IdentityError as e:
        print(f"router: cannot route: {e}", file=sys.stderr, flush=True)
        return 2
    try:
        bus = Bus.open(args.identity, conf)   # its liveliness token: `tsc nodes` lists the router
    except zenoh.ZError as e:
        print(f"router: cannot listen on {', '.join(listen)}: {e}", file=sys.stderr, flush=True)
        return 2
    with bus:
        shutdown = bus.install_signal_handlers()
        rules = "mutual TLS, the registry's rules" if tls else "plain TCP, NO access control"
        print(f"router: routing on {', '.join(listen)}"
              f"{' to ' + ', '.join(args.connect) if args.connect else ''} as {args.identity!r} ({rules})",
              flush=True)
        while not shutdown.wait(0.5):
            pass
    print("router: stopped", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="where the site's clients reach it (repeatable; default tls/127.0.0.1:PORT, or tcp/ "
                        "without --tls)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another site's router (repeatable)")
    p.add_argument("--zenoh-port", type=int, default=7447, help="the default --listen port (default %(default)s)")
    p.add_argument("--tls", metavar="DIR", help="mutual TLS with the router identity's certificate from DIR, and "
                                                "the registry's access control")
    p.add_argument("--identity", default=IDENTITY, help="its certificate's name under --tls (default %(default)s)")
    return p


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
