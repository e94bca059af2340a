"""The topic registry: every key expression of tsc-twin, its message type, rate and QoS.

This table is the single source of truth. The bus helper, recorder, replay and viewer ask it;
no other module hard-codes a key. Add a stream here first, then publish it.

`reliable=True` streams are published with Reliability.RELIABLE and CongestionControl.BLOCK:
under a flood Zenoh's default DROP silently loses most small messages, which is fine for a
camera but not for a demonstration, a plan or an e-stop. High-rate telemetry stays on DROP so
a slow consumer can never stall a 1 kHz producer; the recorder counts any gap it causes.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Iterable

import zenoh
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import Message

from schemas.gen import tsc_pb2 as tsc

ROOT = "tsc"
ALIVE = f"{ROOT}/@alive"  # liveliness tokens tsc/@alive/<service>; not data, never recorded
ALL = f"{ROOT}/**"        # every stream (the recorder's default)

# ---- every key, named once -------------------------------------------------------------
# Services import these names; a `"tsc/` literal anywhere else fails tests/test_house.py.
SHELF_RAW = "tsc/shelf/raw"
SHELF_JOINTS = "tsc/shelf/joints"
SHELF_STATUS = "tsc/shelf/status"
DEMO = "tsc/demo/*"                  # family: one key per take, see demo_key()
TWIN_JOINTS = "tsc/twin/joints"
TWIN_TF = "tsc/twin/tf"
TWIN_SCENE = "tsc/twin/scene"
TWIN_TASK = "tsc/twin/task"
SIM_STATUS = "tsc/sim/status"
LEARNER_STEP = "tsc/learner/step"
LEARNER_EPISODE = "tsc/learner/episode"
PLAN_CANDIDATE = "tsc/plan/candidate"   # a planner's proposal: nothing moves on it alone
PLAN_VERDICT = "tsc/plan/verdict"       # the twin's approval or rejection, naming the candidate by digest
TWIN_WATCH = "tsc/twin/watch"
TWIN_GATE = "tsc/twin/gate"
ACTUATOR_COMMAND = "tsc/actuator/command"
ACTUATOR_FEEDBACK = "tsc/actuator/feedback"
ACTUATOR_STATUS = "tsc/actuator/status"
ESTOP = "tsc/actuator/estop"          # engage only: anyone authenticated may stop the drives
ESTOP_RELEASE = "tsc/actuator/release"  # re-enable after an e-stop: operators only
CAN_FRAMES = "tsc/can/frames"
LOG = "tsc/log/*"                    # family: one key per service, see log_key()
CLOCK = "tsc/clock/offset/*"         # family: one key per service, see clock_key()
RECORDER_STATUS = "tsc/recorder/status"
VIEWER_STATUS = "tsc/viewer/status"
RUN_SUMMARY = "tsc/run/summary"
AUDIT_STATUS = "tsc/audit/status"
FOXGLOVE_STATUS = "tsc/foxglove/status"
# queryables
SIM_RESET = "tsc/sim/reset"
SIM_STEP = "tsc/sim/step"
SHELF_TAKE = "tsc/shelf/take"
SKILL_REQUEST = "tsc/skill/request"
CLOCK_SYNC = "tsc/clock/sync"


def demo_key(take: str) -> str:
    return DEMO.replace("*", take)


def log_key(service: str) -> str:
    return LOG.replace("*", service)


def clock_key(service: str) -> str:
    return CLOCK.replace("*", service)


@dataclass(frozen=True)
class Topic:
    key: str                   # key expression; `*` marks a family (tsc/demo/<take>)
    msg: type[Message]         # protobuf type of the payload
    rate_hz: float | None      # expected rate; None for event-driven streams
    reliable: bool             # True: RELIABLE + CongestionControl.BLOCK
    producer: str              # the service that publishes it
    doc: str
    consumers: tuple[str, ...] = ()  # services that subscribe (the recorder takes every stream)

    @property
    def schema_name(self) -> str:
        return self.msg.DESCRIPTOR.full_name


@dataclass(frozen=True)
class Service:
    """A queryable: request/reply on one key (lock-step sim, take control)."""
    key: str
    request: type[Message]
    reply: type[Message]
    server: str
    doc: str
    clients: tuple[str, ...] = ()    # services that call it


TOPICS: tuple[Topic, ...] = (
    # shelf: the potentiometer demonstration shelf
    Topic(SHELF_RAW, tsc.ShelfRaw, 200.0, False, "shelf", "raw 12-bit A/D counts per STM32 frame"),
    Topic(SHELF_JOINTS, JointStates, 200.0, False, "shelf",
          "calibrated, Kalman-filtered robot joint angles (rad) and velocities (rad/s)",
          consumers=("sim",)),
    Topic(SHELF_STATUS, tsc.ShelfStatus, 1.0, True, "shelf", "link state, frame counters, gaps, rate",
          consumers=("launch",)),
    Topic(DEMO, tsc.Demonstration, None, True, "shelf",
          "a finished demonstration take, announced once under its name",
          consumers=("learner", "launch")),
    # sim: the MuJoCo twin
    Topic(TWIN_JOINTS, JointStates, 200.0, False, "sim",
          "twin joint positions (rad): in mirror mode every shelf pose that passes the twin's gate "
          "(the newest counts: DROP, and the actuator's watchdog holds on silence)",
          consumers=("actuator",)),
    Topic(TWIN_TF, FrameTransforms, 8.0, True, "sim", "body poses of the twin (Foxglove/Rerun 3D)"),
    Topic(TWIN_SCENE, SceneUpdate, 0.2, True, "sim", "twin geometry from the MuJoCo model"),
    Topic(TWIN_TASK, tsc.TwinTask, 8.0, True, "sim", "wheel angle, palm distances, fingertip, reward terms"),
    Topic(PLAN_VERDICT, tsc.PlanVerdict, None, True, "sim",
          "the twin's verdict on a candidate (by content digest): approved, or every reason it is not",
          consumers=("actuator", "launch", "learner")),
    Topic(TWIN_WATCH, tsc.TwinWatch, 50.0, True, "sim",
          "while the drives play: the twin's predicted positions against the drives' feedback",
          consumers=("launch",)),
    Topic(TWIN_GATE, tsc.MirrorGate, 1.0, True, "sim",
          "mirror mode: whether shelf poses pass the twin (limits, contacts), and why not",
          consumers=("actuator",)),
    Topic(SIM_STATUS, tsc.ServiceStatus, 1.0, True, "sim",
          "sim service counters: resets, steps, errors, mirrored/rejected samples, plans checked/rejected"),
    # learner
    Topic(LEARNER_STEP, tsc.LearnerStep, 50.0, False, "learner", "per-step training metrics (decimated)"),
    Topic(LEARNER_EPISODE, tsc.LearnerEpisode, None, True, "learner", "per-episode return, steps, wall time",
          consumers=("launch",)),
    Topic(PLAN_CANDIDATE, tsc.Trajectory, None, True, "learner",
          "candidate joint trajectory (rad): the drives play it only once the twin approves it",
          consumers=("sim", "actuator", "launch")),
    # actuator: CANopen CiA 402 drives
    Topic(ACTUATOR_COMMAND, JointStates, 250.0, False, "actuator", "set-points sent to the drives (rad)",
          consumers=("sim",)),
    Topic(ACTUATOR_FEEDBACK, JointStates, 250.0, False, "actuator", "actual positions from the drives (rad)",
          consumers=("sim",)),
    Topic(ACTUATOR_STATUS, tsc.ActuatorStatus, 2.0, True, "actuator",
          "CiA 402 state per drive, faults, cycle lateness, deadline misses, the plan gate",
          consumers=("sim", "launch", "operator")),
    Topic(ESTOP, tsc.EStop, None, True, "any", "emergency stop: all drives stop at once",
          consumers=("actuator",)),
    Topic(ESTOP_RELEASE, tsc.EStopRelease, None, True, "operator",
          "release the e-stop: the drives re-enable (a person's decision, so an operator's identity only)",
          consumers=("actuator",)),
    Topic(CAN_FRAMES, tsc.CanFrames, 250.0, True, "actuator", "every CAN frame, batched per cycle",
          consumers=("launch",)),
    # everyone
    Topic(LOG, Log, None, True, "any", "service log lines (foxglove.Log)"),
    Topic(CLOCK, tsc.ClockOffset, 0.2, True, "any",
          "across hosts: each process's clock offset to the conducting host's, and its uncertainty",
          consumers=("actuator", "launch")),
    Topic(RECORDER_STATUS, tsc.ServiceStatus, 1.0, True, "recorder", "messages written, gaps, rejects, file",
          consumers=("launch",)),
    Topic(VIEWER_STATUS, tsc.ServiceStatus, 1.0, True, "viewer",
          "live viewer: messages drawn, rejected, gaps, backlog, dropped, lag",
          consumers=("launch",)),
    Topic(RUN_SUMMARY, tsc.RunSummary, None, True, "launch", "end-of-run summary of `make up`",
          consumers=("launch",)),   # a deployment's other hosts follow the run (conductor --follow)
    Topic(AUDIT_STATUS, tsc.SecurityAudit, 1.0, True, "audit",
          "what the access control refused (identity, action, key) and refused TLS handshakes"),
    Topic(FOXGLOVE_STATUS, tsc.ServiceStatus, 1.0, True, "foxglove",
          "live Foxglove bridge (optional): messages forwarded, rejected, unregistered; channels, clients"),
)

# The links that leave the bus, for the picture: (from, link, to).
OFF_BUS = (
    ("human on shelf (or emulators/shelf.py on a pty)", "serial, services/shelf/PROTOCOL.md", "shelf"),
    ("actuator", "CAN, CiA 402 at 4 ms", "drives (or emulators/drives.py, a process of its own)"),
    ("recorder", "MCAP", "recordings/*.mcap"),
    ("recordings/*.mcap", "replay", "the bus, or the viewer offline"),
    ("foxglove", "every key, Foxglove WebSocket :8765", "the Foxglove app (make up FOXGLOVE=1)"),
)

# People, not processes: identities the registry names that no launcher starts (a console's user).
PEOPLE = ("operator",)

# Tools a person runs against the bus, which no launcher starts either: identities with rules of their
# own. The replay may put only under REPLAY_ROOT (`--prefix replay`): on a secured bus a recording must
# not pass for the live producers (services/security.py).
TOOLS = ("replay",)
REPLAY_ROOT = "replay"

# Forwarders: a zenoh router (services/router) passes on what others put, so a node behind it sees
# the router's certificate on every message. The router checks its clients' puts against the rules;
# the nodes behind it let the router through, and believe an approval only by the twin's signature
# (services/signing.py), never by the link it came on.
FORWARDERS = ("router",)

# Services that take every stream (`tsc/**`) and so are no one topic's listed consumer.
TAKES_EVERYTHING = ("recorder", "viewer")

# Services a deployment may run but none needs (`make up FOXGLOVE=1`): not in services_named(), so
# no launch or deployment has to start them; still identities (a certificate, their rules) and
# allowed on any one host of a deployment file. The Foxglove bridge also takes every stream.
OPTIONAL = ("foxglove",)

SERVICES: tuple[Service, ...] = (
    Service(SIM_RESET, tsc.SimResetRequest, tsc.SimResetReply, "sim", "lock-step: reset the twin",
            clients=("learner",)),
    Service(SIM_STEP, tsc.SimStepRequest, tsc.SimStepReply, "sim", "lock-step: one control step",
            clients=("learner",)),
    Service(SHELF_TAKE, tsc.TakeRequest, tsc.TakeReply, "shelf", "start/stop/status of a demonstration take",
            clients=("launch", "shelf", "operator")),
    Service(SKILL_REQUEST, tsc.SkillRequest, tsc.SkillReply, "learner",
            "the skill library of a lab session: list, show, perform (one skill or a composed motion, "
            "verified again by the twin), delete", clients=("operator",)),
    Service(CLOCK_SYNC, tsc.ClockSyncRequest, tsc.ClockSyncReply, "launch",
            "across hosts: the reference clock's four-timestamp exchange (services/clock.py)", clients=("any",)),
)


def services_named() -> list[str]:
    """Every service the registry names: producers, consumers, servers, clients, and those that
    take everything ("any", anyone, is no service), less the OPTIONAL ones: the services every launch
    and deployment must run. The launcher's set and the identities follow it (identities add OPTIONAL)."""
    named: dict[str, None] = {}
    for t in TOPICS:
        named.update(dict.fromkeys((t.producer, *t.consumers)))
    for s in SERVICES:
        named.update(dict.fromkeys((s.server, *s.clients)))
    named.update(dict.fromkeys(TAKES_EVERYTHING))
    named.pop("any", None)
    for name in (*PEOPLE, *OPTIONAL, *TOOLS):
        named.pop(name, None)
    return sorted(named)


class UnknownTopic(KeyError):
    pass


def strip_prefix(key: str) -> str:
    """`replay/tsc/shelf/raw` -> `tsc/shelf/raw`: replay may put streams under another root."""
    parts = key.split("/")
    if ROOT in parts:
        return "/".join(parts[parts.index(ROOT):])
    return key


def _matches(pattern: str, key: str) -> bool:
    return zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key))


@lru_cache(maxsize=4096)  # called for every message received: keep it a dict lookup
def topic(key: str) -> Topic:
    """The registered topic a concrete key belongs to (prefix from replay tolerated)."""
    bare = strip_prefix(str(key))
    for t in TOPICS:
        if t.key == bare or ("*" in t.key and _matches(t.key, bare)):
            return t
    raise UnknownTopic(f"key {key!r} is not in the topic registry (schemas/topics.py)")


def service(key: str) -> Service:
    bare = strip_prefix(str(key))
    for s in SERVICES:
        if s.key == bare:
            return s
    raise UnknownTopic(f"key {key!r} is not a registered queryable (schemas/topics.py)")


def topics_matching(pattern: str) -> Iterable[Topic]:
    """Registered topics whose key intersects a pattern such as `tsc/shelf/**`."""
    for t in TOPICS:
        if zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(t.key)):
            yield t


def message_types() -> dict[str, type[Message]]:
    """Full protobuf name -> class, for decoding recordings by their schema name."""
    out: dict[str, type[Message]] = {}
    for t in TOPICS:
        out[t.schema_name] = t.msg
    for s in SERVICES:
        out[s.request.DESCRIPTOR.full_name] = s.request
        out[s.reply.DESCRIPTOR.full_name] = s.reply
    return out


def markdown_table() -> str:
    """The topic table of docs/bus.md is generated from here (tests check it is up to date)."""
    rows = ["| key | type | rate | QoS | producer | consumers | what |", "|---|---|---|---|---|---|---|"]
    for t in TOPICS:
        rate = f"{t.rate_hz:g} Hz" if t.rate_hz else "event"
        qos = "reliable, block" if t.reliable else "reliable, drop"
        rows.append(f"| `{t.key}` | `{t.schema_name}` | {rate} | {qos} | {t.producer} | "
                    f"{', '.join(t.consumers) or '-'} | {t.doc} |")
    for s in SERVICES:
        rows.append(f"| `{s.key}` (query) | `{s.request.DESCRIPTOR.full_name}` -> "
                    f"`{s.reply.DESCRIPTOR.full_name}` | per call | reliable | {s.server} | "
                    f"{', '.join(s.clients)} | {s.doc} |")
    return "\n".join(rows)


def picture() -> str:
    """Who talks to whom, drawn from the producers, consumers and clients above (the README's picture)."""
    width = max(len(t.key) for t in TOPICS) + 4
    left = max(len(t.producer) for t in TOPICS) + 1
    lines = []
    for producer in dict.fromkeys(t.producer for t in TOPICS):
        for k, t in enumerate(t for t in TOPICS if t.producer == producer):
            head = (producer if k == 0 else "").ljust(left)
            lines.append(f" {head}──{t.key}──".ljust(left + width + 5, "─") + "▶ " + (", ".join(t.consumers) or "·"))
    lines.append("")
    for s in SERVICES:
        for client in s.clients:
            lines.append(f" {client.ljust(left)}──{s.key}?──".ljust(left + width + 5, "─") + f"▶ {s.server} (query)")
    lines.append("")
    lines.append(f" every key {ALL} ──▶ {' and '.join(TAKES_EVERYTHING)}  (· = recorded and viewed only)")
    for src, link, dst in OFF_BUS:
        lines.append(f" {src} ──{link}──▶ {dst}")
    return "\n".join(lines)


# The generated sections and the page each lives in (paths from the repository root).
GENERATED_IN = {"picture": "README.md", "topics": "docs/bus.md"}
REGENERATE = "python -m schemas.topics --write"


def update_readme(path: str) -> list[str]:
    """Rewrite the generated sections a markdown file holds (`picture`, `topics`), and return their
    names; the rest of the file is left as it is. `python -m schemas.topics --readme PATH`."""
    import re
    text = open(path).read()
    done = []
    for name, body in (("topics", markdown_table()), ("picture", f"```\n{picture()}\n```")):
        begin = f"<!-- SECTION:{name} (generated: {REGENERATE}) -->"
        pattern = re.compile(rf"<!-- SECTION:{name}[^>]*-->.*?<!-- /SECTION:{name} -->", re.S)
        text, n = pattern.subn(lambda _: f"{begin}\n{body}\n<!-- /SECTION:{name} -->", text, count=1)
        done += [name] * n
    open(path, "w").write(text)
    return done


def write_docs(root: str | None = None) -> list[str]:
    """Regenerate every generated section where it lives (GENERATED_IN): the README's picture and
    docs/bus.md's topic table. Returns what is missing (a page without its section), empty if none."""
    import os
    root = root or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    missing = []
    for page in dict.fromkeys(GENERATED_IN.values()):
        done = update_readme(os.path.join(root, page))
        missing += [f"{page} has no SECTION:{name}" for name, p in GENERATED_IN.items()
                    if p == page and name not in done]
    return missing


if __name__ == "__main__":
    import sys
    if len(sys.argv) == 3 and sys.argv[1] == "--readme":
        update_readme(sys.argv[2])
    elif sys.argv[1:] == ["--write"]:
        problems = write_docs()
        for line in problems:
            print(f"schemas.topics: {line} (add its <!-- SECTION:... --> markers)", file=sys.stderr)
        sys.exit(1 if problems else 0)
    elif len(sys.argv) > 1:
        print("usage: python -m schemas.topics [--write | --readme PATH]  (no argument: print both)",
              file=sys.stderr)
        sys.exit(2)
    else:
        print(picture(), markdown_table(), sep="\n\n")
