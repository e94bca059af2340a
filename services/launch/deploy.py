"""A deployment as data: which services run on which host, and how the hosts meet.

    make up HOSTS=deploy/lab.json5 HOST=robot       # on the robot's PC: its share of the set
    python -m services.launch up --hosts deploy/lab.json5 --host robot
    python -m services.launch.deploy check deploy/lab.json5     # validate, print each host's share

The file (JSON5):

    {
      port: 7447,                    // each host's meeting point, on its own address
      tls: "recordings/certs",       // the CA and identities (make certs); omit for plain TCP
      hosts: {
        "shelf-pc": {address: "10.77.0.1", services: ["shelf"]},
        trainer:    {address: "10.77.0.2", services: ["learner"]},
        robot:      {address: "10.77.0.3", services: ["sim", "actuator", "recorder", "launch"]},
        station:    {address: "10.77.0.4", services: ["viewer"]},
      },
    }

Services are the registry's names (schemas/topics.py); `launch` is `make up`'s conductor. Each
named service runs on exactly one host, and every service the registry names runs somewhere, so a
deployment and the registry cannot drift apart silently. An optional service (topics.OPTIONAL: the
Foxglove bridge, `foxglove`) may run on one host, and the host that names it starts it. The hosts
meet as peers (services/bus.py): every service listens on its host's address and connects to every
host's port there.
"""
from __future__ import annotations

import argparse
import ipaddress
import sys
from dataclasses import dataclass
from pathlib import Path

import json5

from schemas import topics
from services.bus import DEFAULT_PORT

CONDUCTOR = "launch"   # the registry's name for make up's conductor (services/launch/conductor.py)


class DeploymentError(ValueError):
    pass


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    services: tuple[str, ...]


@dataclass(frozen=True)
class Deployment:
    path: Path
    port: int
    tls: Path | None
    hosts: dict[str, Host]

    def host(self, name: str) -> Host:
        if name not in self.hosts:
            raise DeploymentError(f"{self.path}: no host {name!r} (hosts: {', '.join(self.hosts)})")
        return self.hosts[name]

    def endpoints(self) -> list[str]:
        """Every host's meeting point: what each service connects to."""
        proto = "tls" if self.tls else "tcp"
        return [f"{proto}/{h.address}:{self.port}" for h in self.hosts.values()]

    def env(self, host: str) -> dict[str, str]:
        """The bus settings every service on `host` gets (services/bus.py reads them)."""
        env = {"TSC_ADDRESS": self.host(host).address, "TSC_ZENOH_PORT": str(self.port),
               "TSC_CONNECT": ",".join(self.endpoints()), "TSC_HOST": host}
        if self.tls:
            env["TSC_TLS_DIR"] = str(self.tls)
        return env

    def where(self, service: str) -> str:
        return next(h.name for h in self.hosts.values() if service in h.services)


def load(path: str | Path) -> Deployment:
    path = Path(path)
    try:
        data = json5.loads(path.read_text())
    except OSError as e:
        raise DeploymentError(f"{path}: {e.strerror}") from None
    except ValueError as e:
        raise DeploymentError(f"{path}: not JSON5: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("hosts"), dict) or not data["hosts"]:
        raise DeploymentError(f"{path}: needs a `hosts` object naming at least one host")
    unknown = set(data) - {"port", "tls", "hosts"}
    if unknown:
        raise DeploymentError(f"{path}: unknown field(s) {', '.join(sorted(unknown))} (port, tls, hosts)")
    required = set(topics.services_named())
    known = required | set(topics.OPTIONAL)
    hosts: dict[str, Host] = {}
    placed: dict[str, str] = {}
    for name, h in data["hosts"].items():
        if not isinstance(h, dict) or "address" not in h or not isinstance(h.get("services"), list):
            raise DeploymentError(f"{path}: host {name!r} needs an `address` and a `services` list")
        try:
            ipaddress.ip_address(h["address"])
        except ValueError:
            raise DeploymentError(f"{path}: host {name!r}: {h['address']!r} is not an IP address") from None
        for s in h["services"]:
            if s not in known:
                raise DeploymentError(f"{path}: host {name!r} runs {s!r}, which the registry does not name "
                                      f"(services: {', '.join(sorted(known))})")
            if s in placed:
                raise DeploymentError(f"{path}: {s!r} is on both {placed[s]!r} and {name!r}; a service runs once")
            placed[s] = name
        hosts[name] = Host(name, h["address"], tuple(h["services"]))
    missing = sorted(required - set(placed))
    if missing:
        raise DeploymentError(f"{path}: the registry names {', '.join(missing)}, which no host runs")
    addresses = [h.address for h in hosts.values()]
    if len(set(addresses)) != len(addresses):
        raise DeploymentError(f"{path}: two hosts share an address")
    tls = data.get("tls")   # relative to where make runs (the repository), like every make variable
    return Deployment(path, int(data.get("port", DEFAULT_PORT)), Path(tls).resolve() if tls else None, hosts)


def main(args: argparse.Namespace) -> int:
    try:
        d = load(args.file)
    except DeploymentError as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 2
    print(f"deploy: {d.path}: {len(d.hosts)} hosts meeting as peers on port {d.port} "
          f"({'mutual TLS, CA ' + str(d.tls) if d.tls else 'plain TCP: no authentication'})")
    for h in d.hosts.values():
        print(f"  {h.name:12s} {h.address:15s} {', '.join(h.services)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.launch.deploy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="validate a deployment file against the registry and print each host's share")
    c.add_argument("file", type=Path)
    return p


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
