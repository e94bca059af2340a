"""Bus messages -> Rerun. The same code serves the live bus and an MCAP file.

`TwinRecording.ingest(key, payload, meta)` decodes one payload by its registered key, counts it,
and hands it to the views that draw its key (services/viewer/views.py: the robot, the shelf, the
twin, the learner, the plan, the drives, the services' status). High-rate numbers are buffered
and sent as columns at each `flush()`, 3D poses decimated to `pose_hz` per copy of the robot
(views.py says how).

Timelines: `wall_time` (the publisher's stamp, or the receive time when there is none) on
everything, `sim_time` (TwinTask.sim_time_s) on the twin's streams, `episode` on episode returns,
`plan_time` / `demo_time` inside a plan or demonstration.
"""
from __future__ import annotations

import logging
import time
from collections import Counter
from typing import Callable

import rerun as rr
from google.protobuf.message import DecodeError, Message

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import GapCounter, Meta
from services.viewer import blueprint as bp
from services.viewer.geometry import Kinematics
from services.viewer.views import (Canvas, DrivesView, LearnerView, PlanView, RobotView, ShelfView, StatusView,
                                   TwinView)
from twin.recording import RecordedMessage

log = logging.getLogger("tsc.viewer")

STATUS_TABLE_HEADER = "| key | received | gaps | rejected | dropped |"   # /status/viewer, per key


class Rejected(ValueError):
    pass


def decode(key: str, payload: bytes, schema_name: str | None = None) -> tuple[topics.Topic | None, Message]:
    """Payload -> message by the registry (or, for an unregistered key, by the recording's schema)."""
    try:
        spec = topics.topic(key)
        msg_type = spec.msg
    except topics.UnknownTopic:
        spec, msg_type = None, topics.message_types().get(schema_name or "")
        if msg_type is None:
            raise Rejected(f"{key!r} is not a registered topic and its schema {schema_name!r} is unknown")
    try:
        return spec, msg_type.FromString(payload)
    except (DecodeError, RuntimeError) as e:
        raise Rejected(f"{key}: payload does not decode as {msg_type.DESCRIPTOR.full_name}: {e}") from e


def _wall(meta: Meta) -> int:
    return meta.stamp_ns if meta.stamp_ns > 0 else meta.recv_ns


class TwinRecording:
    """Draws tsc-twin's streams into the current Rerun recording: decodes, counts, and routes each
    key to its views."""

    def __init__(self, kinematics: list[Kinematics] | None = None, pose_hz: float = 30.0,
                 draw_model: bool = False) -> None:
        """kinematics: models for the ghost and drive copies; each copy uses the first that knows its
        joints (the BHR model for exp2, the planar arm for exp1). draw_model: draw the twin from the
        first model until the sim's SceneUpdate arrives (for recordings without a scene)."""
        self.kins = list(kinematics or [])
        self.canvas = Canvas()
        self.series = self.canvas.series
        self.received: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.failed: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()   # live: shed unread because the viewer fell behind
        self.gaps = GapCounter()                  # lost on the bus (a dropped message is no gap)
        self.last_error = ""
        self.first_wall_ns: int | None = None
        self.last_wall_ns = 0
        self._reject_log_at: dict[str, float] = {}
        self.robot = RobotView(self.canvas, self.kins, pose_hz, draw_model)
        self.shelf = ShelfView(self.canvas, self.robot)
        self.twin = TwinView(self.canvas)
        self.learner = LearnerView(self.canvas)
        self.plan = PlanView(self.canvas)
        self.drives = DrivesView(self.canvas)
        self.status = StatusView(self.canvas)
        robot, plan = self.robot, self.plan
        # key -> the views' handlers that draw it, in this order
        self.handlers: dict[str, tuple[Callable[[Message, Meta], None], ...]] = {
            topics.SHELF_RAW: (self.shelf.raw,), topics.SHELF_JOINTS: (robot.shelf_joints,),
            topics.SHELF_STATUS: (self.shelf.status,), topics.DEMO: (self.shelf.demo,),
            topics.TWIN_JOINTS: (robot.twin_joints,), topics.TWIN_TF: (robot.twin_tf,),
            topics.TWIN_SCENE: (robot.twin_scene,), topics.TWIN_TASK: (self.twin.task,),
            topics.TWIN_GATE: (self.twin.mirror_gate,),
            topics.LEARNER_STEP: (self.learner.step,), topics.LEARNER_EPISODE: (self.learner.episode,),
            topics.PLAN_CANDIDATE: (plan.candidate,), topics.PLAN_VERDICT: (plan.verdict,),
            topics.TWIN_WATCH: (plan.watch,),
            topics.ACTUATOR_COMMAND: (robot.actuator_command,),
            # the drives' joints and pose, then (while a plan plays) its executed path
            topics.ACTUATOR_FEEDBACK: (robot.actuator_feedback, plan.actuator_feedback),
            # a plan's playback begins (or ends) before the drives' panel says so
            topics.ACTUATOR_STATUS: (plan.actuator_status, self.drives.status),
            topics.ESTOP: (self.drives.estop,), topics.ESTOP_RELEASE: (self.drives.estop_release,),
            topics.CAN_FRAMES: (self.drives.can_frames,),
            topics.LOG: (self.status.log,), topics.RUN_SUMMARY: (self.status.run_summary,),
            topics.AUDIT_STATUS: (self.status.audit,),
            topics.CLOCK: (self.status.clock,),
            topics.VIEWER_STATUS: (),  # our own heartbeat: drawn locally already
        }

    # ---- entry points -------------------------------------------------------------------
    def ingest(self, key: str, payload: bytes, meta: Meta, schema_name: str | None = None) -> bool:
        """Decode and draw one payload; False (counted, logged, nothing lost) when it is rejected."""
        bare = topics.strip_prefix(key)
        try:
            spec, msg = decode(bare, payload, schema_name)
        except Rejected as e:
            self._reject(bare, str(e))
            return False
        return self.draw(bare, spec, msg, meta)

    def ingest_recorded(self, m: RecordedMessage) -> bool:
        """One message of a recording (twin/recording.py) read back."""
        return self.ingest(m.key, m.data, Meta(m.key, m.sequence, m.publish_time, m.log_time), m.schema_name)

    # Keys whose messages the drawing splits into series of their own by a field (the twin's three
    # worlds by mode, the agents of a batch): a viewer behind keeps each of those on screen, as it
    # keeps each key (stream_of).
    SPLIT_BY = {topics.TWIN_TASK: (tsc.TwinTask, "mode"), topics.LEARNER_STEP: (tsc.LearnerStep, "agent")}

    def stream_of(self, key: str, payload: bytes) -> str:
        """The series a message feeds: its key, or key#field for a key the drawing splits."""
        split = self.SPLIT_BY.get(topics.strip_prefix(key))
        if split is None:
            return key
        cls, field = split
        try:
            return f"{key}#{getattr(cls.FromString(payload), field)}"
        except Exception:   # malformed: ingest rejects and counts it, if it is drawn at all
            return key

    def drop(self, key: str, seq: int) -> None:
        """Count a message shed unread (live, behind): it reached us, so it is no gap on the bus."""
        bare = topics.strip_prefix(key)
        self.dropped[bare] += 1
        self.gaps.see(bare, seq)

    def draw(self, key: str, spec: topics.Topic | None, msg: Message, meta: Meta) -> bool:
        self.received[key] += 1
        self.gaps.see(key, meta.seq)
        wall = _wall(meta)
        self.first_wall_ns = wall if self.first_wall_ns is None else min(self.first_wall_ns, wall)
        self.last_wall_ns = max(self.last_wall_ns, wall)
        handlers = self.handlers.get(spec.key) if spec is not None else None
        if handlers is None and spec is not None and spec.msg is tsc.ServiceStatus:
            handlers = (self.status.service,)  # any service's heartbeat (sim, recorder, ...) gets a panel
        if handlers is None:
            return True  # registered but not drawn (none today), or decodable by schema only
        try:
            drawn = Meta(key, meta.seq, wall, meta.recv_ns)
            for handler in handlers:
                handler(msg, drawn)
        except Exception as e:  # a malformed message must not stop the viewer
            self.failed[key] += 1
            self._reject(key, f"could not draw: {type(e).__name__}: {e}", count=False)
            log.debug("draw failed for %s", key, exc_info=True)
            return False
        return True

    def flush(self) -> None:
        self.robot.flush()   # first: the limit rows it adds go out with the series
        self.series.flush()

    def _reject(self, key: str, why: str, count: bool = True) -> None:
        if count:
            self.rejected[key] += 1
        self.last_error = why
        now = time.monotonic()
        if now - self._reject_log_at.get(key, 0.0) >= 1.0:
            self._reject_log_at[key] = now
            log.warning("viewer: rejected %s (%s); %d rejected, %d undrawable so far on this key",
                        key, why, self.rejected[key], self.failed[key])

    # ---- the viewer's own status --------------------------------------------------------
    def counters(self) -> dict[str, int]:
        return {"received": sum(self.received.values()), "rejected": sum(self.rejected.values()),
                "undrawable": sum(self.failed.values()), "gaps": sum(self.gaps.gaps.values()),
                "dropped": sum(self.dropped.values()), "rows_sent": self.series.rows_sent}

    def status_markdown(self, extra: dict[str, object] | None = None) -> str:
        c = self.counters()
        lines = [f"### viewer: {c['received']} messages, {c['rejected']} rejected, {c['undrawable']} undrawable, "
                 f"{c['gaps']} gaps, {c['dropped']} dropped (behind)", ""]
        lines += [f"- {k}: {v}" for k, v in (extra or {}).items()]
        lines += ["", STATUS_TABLE_HEADER, "|---|---|---|---|---|"]
        for key in sorted(set(self.received) | set(self.rejected) | set(self.dropped)):
            lines.append(f"| `{key}` | {self.received[key]} | {self.gaps.gaps[key]} | {self.rejected[key]} "
                         f"| {self.dropped[key]} |")
        if not self.kins:
            lines.append("\nghost and drive poses off: no MJCF model (see `--model`)")
        else:
            lines.append("\nghost / drive poses from: " + ", ".join(k.path for k in self.kins))
        if self.last_error:
            lines.append(f"\nlast rejection: {self.last_error}")
        return "\n".join(lines)

    def draw_key(self) -> None:
        """The colour key panel (static: it holds on every timeline)."""
        rr.log(bp.KEY, rr.TextDocument(bp.key_markdown(), media_type=rr.MediaType.MARKDOWN), static=True)

    def draw_status(self, wall_ns: int, extra: dict[str, object] | None = None) -> None:
        self.canvas.text("viewer", wall_ns, self.status_markdown(extra))
