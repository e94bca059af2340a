"""The viewer's drawing, one class per view; `recording.TwinRecording` routes each key to its views.

    RobotView    each joint's series beside its limits, and the 3D copies: the twin (its transforms
                 and scene), the shelf's ghost, the drives' command and actual poses
    ShelfView    the shelf's raw counts (and their calibrated angles), its status panel, demonstrations
    TwinView     the twin's task (wheel, palms, fingertip, reward terms, its panel), mirror mode's gate
    LearnerView  reward terms and losses per agent, episode returns
    PlanView     the candidate, the twin's verdict and the path it verified, the watch's divergence,
                 and the executed path while the drives play it
    DrivesView   the actuator's panel and figures, e-stops, CAN frames
    StatusView   every service's status panel, the run summary, access control's refusals, logs,
                 and across hosts each process's clock offset to the reference and its uncertainty

They draw through one `Canvas`: the series buffer (sent as columns at each flush), the timelines,
status panels, events, phases and the blueprint, which more than one view changes (new joints,
exp1's fingertip plot). High-rate numbers (shelf 200 Hz, drives 250 Hz) are buffered per entity and
sent as columns (`rr.send_columns`) at each `flush()`; 3D poses are decimated to `pose_hz` per
copy of the robot (on message time, so a file and a live run give the same frames); the last pose
is always drawn.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
from foxglove_schemas_protobuf.Log_pb2 import Log
from scipy.spatial.transform import Rotation

from schemas.gen import tsc_pb2 as tsc
from services.bus import Meta
from services.viewer import blueprint as bp
from services.viewer.geometry import Geom, Kinematics, Style, body_pose, from_mujoco, from_scene_update, log_geoms
from twin.robot import BHR_JOINTS, TABLE3_LIMITS_DEG

log = logging.getLogger("tsc.viewer")

# Each overlay a few millimetres larger than the twin and than each other: where two copies
# coincide (the ghost while the twin mirrors it, command vs actual at rest) their surfaces would
# otherwise lie in one plane and flicker (z-fighting).
GHOST_STYLE = Style(alpha=70, tint=bp.color("shelf"), grow_m=0.002)
COMMAND_STYLE = Style(alpha=110, tint=bp.color("command"), grow_m=0.004)
ACTUAL_STYLE = Style(alpha=200, tint=bp.color("actual"), grow_m=0.006)
LIMITS_EVERY_NS = 1_000_000_000   # joint limits drawn beside each joint's series once a second
TASK_GAP_NS = 1_000_000_000       # a twin source silent longer than this gets its plot line broken
# Phases of a run, as the viewer sees them begin (`/logs/phases`).
PHASE_DEMONSTRATION, PHASE_TRAINING, PHASE_VERIFICATION, PHASE_PLAYBACK = (
    "demonstration", "training", "verification", "playback")
# foxglove.Log level -> Rerun's TextLog level (the bus's logging -> foxglove map is services.bus.FOXGLOVE_LEVEL)
_RERUN_LEVEL = {Log.UNKNOWN: "INFO", Log.DEBUG: "DEBUG", Log.INFO: "INFO", Log.WARNING: "WARN", Log.ERROR: "ERROR",
                Log.FATAL: "CRITICAL"}


@dataclass
class _Series:
    names: tuple[str, ...]
    sim: bool
    wall_ns: list[int] = field(default_factory=list)
    sim_s: list[float] = field(default_factory=list)
    values: list[list[float]] = field(default_factory=list)


class SeriesBuffer:
    """Rows of scalars per entity, sent as columns on flush."""

    def __init__(self) -> None:
        self._series: dict[str, _Series] = {}
        self._named: set[str] = set()
        self.rows_sent = 0

    def add(self, entity: str, names: tuple[str, ...], wall_ns: int, values, sim_s: float | None = None,
            colors: list | None = None) -> None:
        s = self._series.get(entity)
        if s is not None and (s.names != names or s.sim != (sim_s is not None)):
            self.flush_one(entity)  # the layout changed (another joint set): send what we have first
            s = None
        if s is None:
            s = self._series[entity] = _Series(names, sim_s is not None)
        if entity not in self._named:
            self._named.add(entity)
            rr.log(entity, rr.SeriesLines(names=list(names), colors=colors), static=True)
        s.wall_ns.append(wall_ns)
        if sim_s is not None:
            s.sim_s.append(sim_s)
        s.values.append(values)

    def flush_one(self, entity: str) -> None:
        s = self._series.pop(entity, None)
        if s is None or not s.values:
            return
        indexes = [rr.TimeColumn("wall_time", timestamp=np.asarray(s.wall_ns, dtype="datetime64[ns]"))]
        if s.sim:
            indexes.append(rr.TimeColumn("sim_time", duration=np.asarray(s.sim_s, dtype=float)))
        values = np.asarray(s.values, dtype=float).reshape(len(s.values), -1)
        rr.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values))
        self.rows_sent += len(s.values)

    def flush(self) -> None:
        for entity in list(self._series):
            self.flush_one(entity)

    def pending(self) -> int:
        return sum(len(s.values) for s in self._series.values())


@dataclass
class _PoseLayer:
    root: str
    style: Style
    last_drawn_ns: int = -(1 << 62)
    pending: tuple | None = None     # (wall_ns, names, positions) not yet drawn
    drawn_geometry: bool = False
    kin: Kinematics | None = None    # the model this copy is posed with
    geom_paths: set[str] = field(default_factory=set)


class _Every:
    """Due once per `period_ns` of the stamps it is asked about."""

    def __init__(self, period_ns: int):
        self.period_ns, self.last = period_ns, -(1 << 62)

    def due(self, stamp_ns: int) -> bool:
        if stamp_ns - self.last >= self.period_ns:
            self.last = stamp_ns
            return True
        return False


def twin_doing(msg: tsc.TwinTask) -> str:
    """What the twin is doing now, in words, from the mode of its latest TwinTask."""
    plan = f"plan `{msg.plan_name}`" if msg.plan_name else "a plan"
    return {
        "mirror": "**mirroring** the demonstrator (the shelf's poses, through the gate)",
        "verified": f"**verified** {plan}: {msg.plan_points} points played flat out",
        "watch": f"**watching** the drives play {plan} (sample {msg.step})",
        "lockstep": f"**stepping the learner's env** in lock-step (episode {msg.episode}, step {msg.step})",
    }.get(msg.mode, f"mode **{msg.mode or '-'}**")


class Canvas:
    """What every view draws with: the series, the timelines, panels, events, phases and the blueprint."""

    def __init__(self) -> None:
        self.series = SeriesBuffer()
        self.sim_time_s: float | None = None   # the twin's (TwinTask), on its streams' sim_time
        self._phase: tuple[str, str] | None = None   # (phase, about what) last marked
        self.blueprint_joints: tuple[str, ...] = BHR_JOINTS  # what open_output's blueprint shows
        self.fingertip = False                 # exp1's fingertip plot shown (a twin reported one)
        self.clocks = False                    # the clock plots shown (a process published its clock)

    def at(self, wall_ns: int, sim: bool = False) -> None:
        rr.reset_time()
        rr.set_time("wall_time", timestamp=np.datetime64(wall_ns, "ns"))
        if sim and self.sim_time_s is not None:
            rr.set_time("sim_time", duration=self.sim_time_s)

    def text(self, panel: str, wall: int, markdown: str) -> None:
        self.at(wall)
        rr.log(bp.status(panel), rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))

    def event(self, wall: int, text: str, level: str = "INFO") -> None:
        self.at(wall)
        rr.log(bp.EVENTS, rr.TextLog(text, level=level))

    def mark_phase(self, wall: int, phase: str, about: str, text: str) -> None:
        """A phase begins: one line on /logs/phases (an event on every timeline), once per (phase, about)."""
        if self._phase == (phase, about):
            return
        self._phase = (phase, about)
        self.at(wall)
        rr.log(bp.PHASES, rr.TextLog(f"{phase}: {text}", level="INFO"))

    def send_blueprint(self) -> None:
        rr.send_blueprint(bp.make_blueprint(self.blueprint_joints, fingertip=self.fingertip, clocks=self.clocks),
                          make_active=True, make_default=True)


class RobotView:
    """Each joint's series beside its limits, and the 3D copies of the robot."""

    def __init__(self, canvas: Canvas, kinematics: list[Kinematics], pose_hz: float, draw_model: bool) -> None:
        self.canvas, self.series, self.kins = canvas, canvas.series, kinematics
        self.pose_period_ns = int(1e9 / pose_hz) if pose_hz > 0 else 0
        self.joints_seen: list[str] = []
        self._scene_digest: bytes | None = None
        self._twin_geom_paths: set[str] = set()
        self._arm_geoms: dict[int, dict[str, list[Geom]]] = {}
        self.layers = {
            "ghost": _PoseLayer(bp.GHOST, GHOST_STYLE),
            "command": _PoseLayer(bp.DRIVES_COMMAND, COMMAND_STYLE),
            "actual": _PoseLayer(bp.DRIVES_ACTUAL, ACTUAL_STYLE),
        }
        self._tf_layer = _PoseLayer(bp.TWIN, Style())
        self._limits = dict(TABLE3_LIMITS_DEG)   # joint -> (lo, hi) deg: drawn on the joint plots
        self._limits_every: dict[str, _Every] = {}
        self._limits_last: dict[str, int] = {}    # joint -> the stamp of its latest series row
        if draw_model and self.kins:
            self._twin_geom_paths = log_geoms(bp.TWIN, from_mujoco(self.kins[0].model))

    def flush(self) -> None:
        for joint, wall in self._limits_last.items():   # the limit lines reach each joint's latest data
            every = self._limits_every[joint]
            if wall > every.last:
                every.last = wall
                self._limits_row(joint, wall)
        for layer in self.layers.values():
            self._draw_pending(layer)
        self._draw_pending_tf()

    # ---- handlers -----------------------------------------------------------------------
    def shelf_joints(self, msg, meta: Meta) -> None:
        names, positions = self.joints(msg, "shelf", meta.stamp_ns)
        self._pose_layer("ghost", meta.stamp_ns, names, positions)

    def twin_joints(self, msg, meta: Meta) -> None:
        self.joints(msg, "twin", meta.stamp_ns, sim=True)

    def actuator_command(self, msg, meta: Meta) -> None:
        names, positions = self.joints(msg, "command", meta.stamp_ns)
        self._pose_layer("command", meta.stamp_ns, names, positions)

    def actuator_feedback(self, msg, meta: Meta) -> None:
        names, positions = self.joints(msg, "actual", meta.stamp_ns)
        self._pose_layer("actual", meta.stamp_ns, names, positions)

    def twin_tf(self, msg, meta: Meta) -> None:
        poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for tf in msg.transforms:
            pos = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
            quat = np.array([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))) or np.linalg.norm(quat) == 0:
                raise ValueError(f"transform of {tf.child_frame_id!r} is not finite")
            quat = quat / np.linalg.norm(quat)
            parent = tf.parent_frame_id
            if parent and parent != "world" and parent in poses:
                # Chained frames: compose into the world frame, the viewer draws every body flat.
                ppos, pquat = poses[parent]
                r = Rotation.from_quat(pquat)
                pos, quat = ppos + r.apply(pos), (r * Rotation.from_quat(quat)).as_quat()
            poses[tf.child_frame_id] = (pos, quat)
        self._tf_layer.pending = (meta.stamp_ns, self.canvas.sim_time_s, poses)
        if meta.stamp_ns - self._tf_layer.last_drawn_ns >= self.pose_period_ns:
            self._draw_pending_tf()

    def twin_scene(self, msg, meta: Meta) -> None:
        # The sim repeats its scene every few seconds for late joiners, freshly stamped: draw it once.
        bare = type(msg)()
        bare.CopyFrom(msg)
        for ent in bare.entities:
            ent.ClearField("timestamp")
        digest = bare.SerializeToString(deterministic=True)
        if digest == self._scene_digest:
            return
        self._scene_digest = digest
        # Replaces the previous scene, or the drawing from --model made before the first scene.
        self._twin_geom_paths = log_geoms(bp.TWIN, from_scene_update(msg), replaces=self._twin_geom_paths)

    # ---- joint plots --------------------------------------------------------------------
    def joints(self, msg, source: str, wall: int, sim: bool = False) -> tuple[list[str], list[float]]:
        names = [j.name for j in msg.joints]
        positions = [j.position for j in msg.joints]
        for name, q in zip(names, positions):
            if not math.isfinite(q):
                raise ValueError(f"joint {name!r} position is {q}")
        for name, q in zip(names, positions):
            self.series.add(bp.joint_series(name, source), (source,), wall, [math.degrees(q)],
                            self.canvas.sim_time_s if sim else None, colors=[bp.color(source)])
            self._joint_limits(name, wall)
        self.note_joints(names)
        return names, positions

    def _joint_limits(self, joint: str, wall: int) -> None:
        """The joint's limits beside its series, a row a second wherever it has data: two flat lines."""
        if joint not in self._limits:
            return
        every = self._limits_every.setdefault(joint, _Every(LIMITS_EVERY_NS))
        self._limits_last[joint] = wall
        if every.due(wall):
            self._limits_row(joint, wall)

    def _limits_row(self, joint: str, wall: int) -> None:
        self.series.add(bp.joint_series(joint, "limits"), ("min", "max"), wall, list(self._limits[joint]),
                        colors=[bp.color("limits")] * 2)

    def note_joints(self, names) -> None:
        """Joints seen on any stream: the blueprint grows a plot for each one it lacks."""
        new = [n for n in names if n not in self.joints_seen]
        if new:
            self.joints_seen.extend(new)
            if not set(self.joints_seen) <= set(self.canvas.blueprint_joints):
                self.canvas.blueprint_joints = tuple(self.joints_seen)
                self.canvas.send_blueprint()

    # ---- 3D copies ----------------------------------------------------------------------
    def _arm(self, kin: Kinematics) -> dict[str, list[Geom]]:
        if id(kin) not in self._arm_geoms:
            arm = kin.arm_bodies()
            self._arm_geoms[id(kin)] = {b: g for b, g in from_mujoco(kin.model).items() if b in arm}
        return self._arm_geoms[id(kin)]

    def _pose_layer(self, name: str, wall: int, names, positions) -> None:
        layer = self.layers[name]
        if layer.kin is None or not layer.kin.knows(names):
            layer.kin = next((k for k in self.kins if k.knows(names)), None)
            if layer.kin is None:
                return
            layer.drawn_geometry = False
        layer.pending = (wall, list(names), list(positions))
        if wall - layer.last_drawn_ns >= self.pose_period_ns:
            self._draw_pending(layer)

    def _draw_pending(self, layer: _PoseLayer) -> None:
        if layer.pending is None or layer.kin is None:
            return
        wall, names, positions = layer.pending
        layer.pending = None
        layer.last_drawn_ns = wall
        arm = self._arm(layer.kin)
        if not layer.drawn_geometry:
            layer.geom_paths = log_geoms(layer.root, arm, layer.style, replaces=layer.geom_paths)
            layer.drawn_geometry = True
        self.canvas.at(wall)
        for body, (pos, quat) in layer.kin.poses(names, positions).items():
            if body in arm:
                rr.log(f"{layer.root}/{bp.part(body)}", body_pose(pos, quat))

    def _draw_pending_tf(self) -> None:
        layer = self._tf_layer
        if layer.pending is None:
            return
        wall, sim_s, poses = layer.pending
        layer.pending = None
        layer.last_drawn_ns = wall
        rr.reset_time()
        rr.set_time("wall_time", timestamp=np.datetime64(wall, "ns"))
        if sim_s is not None:
            rr.set_time("sim_time", duration=sim_s)
        for body, (pos, quat) in poses.items():
            rr.log(f"{bp.TWIN}/{bp.part(body)}", body_pose(pos, quat))


class ShelfView:
    """The shelf's raw counts beside the calibrated angles, its status panel, and demonstrations."""

    def __init__(self, canvas: Canvas, robot: RobotView) -> None:
        self.canvas, self.series, self.robot = canvas, canvas.series, robot
        self._converters: dict[str, object] = {}
        self._take_active = False

    def raw(self, msg, meta: Meta) -> None:
        counts = list(msg.counts)
        if not counts:
            return
        self.series.add(bp.SHELF_RAW, tuple(f"ch{i}" for i in range(len(counts))), meta.stamp_ns, counts)
        conv = self._raw_converter(msg.shelf_id)
        if conv is not None and len(counts) == conv.config.n_channels:
            # Raw = calibrated but unfiltered: next to the filtered `shelf` series it shows the Kalman filter.
            rad, valid = conv.robot_rad(counts)
            for joint, q, ok in zip(conv.config.joint_names, rad, valid):
                self.series.add(bp.joint_series(joint, "shelf_raw"), ("shelf_raw",), meta.stamp_ns,
                                [math.degrees(q) if ok else math.nan], colors=[bp.color("shelf_raw")])

    def _raw_converter(self, shelf_id: str):
        """The shelf's own counts -> robot angle conversion (its config and calibration files), or None."""
        if shelf_id not in self._converters:
            conv = None
            try:
                from twin.shelf_model import Calibration, Converter, ShelfConfig
                config = ShelfConfig.load(shelf_id or "default")
                conv = Converter(config, Calibration.load_or_nominal(config))
            except (ImportError, OSError, ValueError, KeyError, TypeError) as e:
                log.info("viewer: no calibration for shelf %r (%s): raw counts only", shelf_id, e)
            self._converters[shelf_id] = conv
        return self._converters[shelf_id]

    def status(self, msg, meta: Meta) -> None:
        self.series.add(bp.SHELF_HEALTH, ("rate_hz", "gaps"), meta.stamp_ns, [msg.rate_hz, float(msg.gaps)])
        link = "connected" if msg.connected else "**DISCONNECTED**"
        take = f"recording take `{msg.take_name}`" if msg.take_active else "no take running"
        if msg.take_active and not self._take_active:
            self.canvas.mark_phase(meta.stamp_ns, PHASE_DEMONSTRATION, msg.take_name,
                                   f"take `{msg.take_name}` recording on shelf `{msg.shelf_id}`")
        self._take_active = msg.take_active
        self.canvas.text("shelf", meta.stamp_ns, "\n".join([
            f"### shelf `{msg.shelf_id}` on `{msg.port}`: {link}", "",
            f"- {msg.rate_hz:.1f} frames/s, {msg.frames_good} good, {msg.gaps} gaps, {msg.reconnects} reconnects",
            f"- rejected: {msg.frames_bad_crc} bad CRC, {msg.frames_malformed} malformed, "
            f"{msg.bytes_skipped} bytes skipped, {msg.rejected_samples} samples",
            f"- outage {msg.outage_s:.2f} s; {take}",
            f"- last error: {msg.last_error or '-'}"]))

    def demo(self, msg, meta: Meta) -> None:
        names = list(msg.joint_names)
        self.robot.note_joints(names)
        if msg.samples:
            t = np.array([s.t_s for s in msg.samples], dtype=float)
            q = np.degrees(np.array([list(s.positions_rad) for s in msg.samples], dtype=float))
            # On wall_time as it happened: the take ended when it was announced.
            wall = np.asarray(meta.stamp_ns - np.round((t[-1] - t) * 1e9).astype(np.int64), dtype="datetime64[ns]")
            for j, name in enumerate(names):
                entity = f"/plots/demo/{bp.part(msg.name or 'take')}/{bp.part(name)}"
                rr.log(entity, rr.SeriesLines(names=[name]), static=True)
                rr.send_columns(entity, indexes=[rr.TimeColumn("demo_time", duration=t),
                                                 rr.TimeColumn("wall_time", timestamp=wall)],
                                columns=rr.Scalars.columns(scalars=q[:, j]))
        duration = msg.samples[-1].t_s - msg.samples[0].t_s if msg.samples else 0.0
        self.canvas.event(meta.stamp_ns, f"demonstration take {msg.name!r} captured: {len(msg.samples)} samples, "
                                         f"{duration:.2f} s, from {msg.source or '?'}, saved to {msg.path or '-'}")


class TwinView:
    """The twin's task state per source (mirror, plan check, watch, lock-step) and its panel; mirror mode's gate."""

    def __init__(self, canvas: Canvas) -> None:
        self.canvas, self.series = canvas, canvas.series
        self._status_ns = -(1 << 62)
        self._mode = ""
        self._task_last_ns: dict[str, int] = {}   # TwinTask.mode -> stamp of its latest point
        self._mirror_gate_open = True

    def task(self, msg, meta: Meta) -> None:
        self.canvas.sim_time_s = msg.sim_time_s
        wall, sim = meta.stamp_ns, msg.sim_time_s
        # One series per twin: the mirror, the plan check and the watch are separate MuJoCo worlds
        # whose wheels stand at different angles at the same moment.
        source = msg.mode or "twin"
        rgb = bp.TWIN_SOURCES.get(source, bp.color("twin"))
        series = ((bp.task_series(bp.WHEEL, source), (f"wheel ({source})",), [rgb], [math.degrees(msg.wheel_rad)]),
                  (bp.task_series(bp.PALMS, source), (f"l_l ({source})", f"l_r ({source})"),
                   [rgb, [int(c * 0.6) for c in rgb]], [msg.palm_dist_left_m, msg.palm_dist_right_m]))
        last = self._task_last_ns.get(source)
        for entity, names, colors, values in series:
            if last is not None and wall - last > TASK_GAP_NS:
                # This twin was silent (the mirror pauses while the drives play): a NaN row ends its
                # line there, so the plot draws no straight line through time it has no data for.
                self.series.add(entity, names, last + 1, [math.nan] * len(values), sim, colors=colors)
            self.series.add(entity, names, wall, values, sim, colors=colors)
        self._task_last_ns[source] = wall
        self.series.add(bp.task_series(bp.WHEEL, "target"), ("target",), wall,
                        [math.degrees(msg.wheel_target_rad)], sim, colors=[bp.color("target")])
        if msg.fingertip_x or msg.fingertip_y or msg.target_x or msg.target_y:
            if not self.canvas.fingertip:
                self.canvas.fingertip = True
                self.canvas.send_blueprint()
            self.series.add(bp.FINGERTIP, ("x", "y", "target x", "target y"), wall,
                            [msg.fingertip_x, msg.fingertip_y, msg.target_x, msg.target_y], sim)
            # exp1's arm moves in the z = 0 plane of the world: show C and T_i in the 3D view too.
            self.canvas.at(wall, sim=True)
            rr.log(bp.TASK_POINTS, rr.Points3D([[msg.fingertip_x, msg.fingertip_y, 0.0], [msg.target_x, msg.target_y, 0.0]],
                                               colors=[[255, 80, 80], [40, 200, 40]], radii=[0.008, 0.012],
                                               labels=["C", f"T{msg.track_point}"]))
        for term, value in sorted(msg.reward_terms.items()):
            self.series.add(bp.reward_series("twin", term), (term,), wall, [value], sim)
        if wall - self._status_ns >= 500_000_000 or msg.mode != self._mode:
            self._status_ns, self._mode = wall, msg.mode
            plan = (f"- plan `{msg.plan_name}`: {msg.plan_points} points played, {msg.clamped_points} clamped, "
                    f"worst l_l + l_r {msg.max_palm_dist_m:.4f} m, final wheel error "
                    f"{math.degrees(msg.wheel_final_error_rad):.2f} deg") if msg.plan_name else "- no plan"
            self.canvas.text("twin", wall, "\n".join([
                f"### twin `{msg.task}`: {twin_doing(msg)}", "",
                f"- mode **{msg.mode or '-'}**, episode {msg.episode} step {msg.step}, sim time {msg.sim_time_s:.3f} s",
                f"- wheel {math.degrees(msg.wheel_rad):.2f} deg (target {math.degrees(msg.wheel_target_rad):.2f}), "
                f"l_l {msg.palm_dist_left_m:.4f} m, l_r {msg.palm_dist_right_m:.4f} m", plan,
                "- reward terms: " + (", ".join(f"{k} {v:.4f}" for k, v in sorted(msg.reward_terms.items())) or "-")]))

    def mirror_gate(self, msg, meta: Meta) -> None:
        """Mirror mode's gate: an event each time it closes or opens."""
        if msg.open != self._mirror_gate_open:
            self._mirror_gate_open = msg.open
            self.canvas.event(meta.stamp_ns, "mirror: poses pass the twin again" if msg.open else
                              f"mirror: the twin holds the drives: {msg.reason}", "INFO" if msg.open else "WARN")


class LearnerView:
    """Reward terms and losses per agent (named by variant and seed), and episode returns."""

    def __init__(self, canvas: Canvas) -> None:
        self.canvas, self.series = canvas, canvas.series
        self._training_runs: set[str] = set()
        self._returns_named: set[str] = set()

    def step(self, msg, meta: Meta) -> None:
        origin = f"learner/a{msg.agent}"
        wall = meta.stamp_ns
        who = bp.agent_label(msg.variant, msg.seed if msg.HasField("seed") else None, msg.agent)
        if msg.run not in self._training_runs:
            self._training_runs.add(msg.run)
            self.canvas.mark_phase(wall, PHASE_TRAINING, msg.run, f"{msg.run or 'a run'} trains ({who} first)")
        self.series.add(bp.reward_series(origin, "R"), (f"R {who}",), wall, [msg.reward])
        for term, value in sorted(msg.reward_terms.items()):
            self.series.add(bp.reward_series(origin, term), (f"{term} {who}",), wall, [value])
        self.series.add(f"{bp.LEARNER_LOSS}/a{msg.agent}", (f"critic {who}", f"actor {who}"), wall,
                        [msg.critic_loss, msg.actor_loss])

    def episode(self, msg, meta: Meta) -> None:
        wall = meta.stamp_ns
        self.canvas.at(wall)
        rr.set_time("episode", sequence=int(msg.episode))
        entity = f"{bp.EPISODE_RETURN}/a{msg.agent}"
        who = bp.agent_label(msg.variant, msg.seed if msg.HasField("seed") else None, msg.agent)
        if entity not in self._returns_named:
            self._returns_named.add(entity)
            rr.log(entity, rr.SeriesLines(names=[who]), static=True)
        rr.log(entity, rr.Scalars([msg.episode_return]))
        self.canvas.event(wall, f"{msg.run or 'run'} {who} episode {msg.episode}: return "
                                f"{msg.episode_return:.3f}, {msg.steps} steps, final wheel {msg.final_wheel_deg:.1f} deg, "
                                f"palm distance {msg.final_palm_dist_m:.4f} m")


class PlanView:
    """A plan's way to the drives on plan_time: the candidate, what the twin verified (its verdict's
    panel too), and what the drives did while they played it; the twin's watch over them."""

    def __init__(self, canvas: Canvas) -> None:
        self.canvas, self.series = canvas, canvas.series
        self._verdicts: dict[str, tsc.PlanVerdict] = {}
        self._playing: int | None = None        # wall ns the plan playing entered "plan" mode
        self._executed_every = _Every(20_000_000)   # the executed path at 50 Hz is plenty for a plot
        self._plans: dict[str, tuple[np.ndarray, list[str], np.ndarray]] = {}   # name -> (t, joints, deg)
        self._executed_named: set[str] = set()

    def candidate(self, msg, meta: Meta) -> None:
        names = list(msg.joint_names)
        if msg.points:
            t = np.array([p.t_s for p in msg.points], dtype=float)
            q = np.degrees(np.array([list(p.positions_rad) for p in msg.points], dtype=float))
            if q.shape[1] != len(names):
                raise ValueError(f"plan {msg.name!r}: {q.shape[1]} positions for {len(names)} joints")
            for j, name in enumerate(names):
                entity = f"{bp.PLAN_CANDIDATE}/{bp.part(name)}"
                rr.log(entity, rr.SeriesLines(names=[f"{name} candidate"], colors=[bp.color("command")]), static=True)
                rr.send_columns(entity, indexes=[rr.TimeColumn("plan_time", duration=t)],
                                columns=rr.Scalars.columns(scalars=q[:, j]))
            self._plans[msg.name] = (t, names, q)
            while len(self._plans) > 8:
                self._plans.pop(next(iter(self._plans)))
        skill = f" (skill {msg.skill.name}, from {msg.skill.origin or '?'})" if msg.skill.name else ""
        self.canvas.mark_phase(meta.stamp_ns, PHASE_VERIFICATION, msg.name, f"plan `{msg.name}`{skill} goes to the twin")
        self.canvas.event(meta.stamp_ns, f"plan {msg.name!r}{skill} from {msg.source or '?'}: {len(msg.points)} points over "
                                         f"{(msg.points[-1].t_s if msg.points else 0):.2f} s for {', '.join(names)}")

    def verdict(self, msg, meta: Meta) -> None:
        """The twin's verdict: its panel, an event, and the path it verified on plan_time, beside
        the candidate and (from the drives' feedback once it plays) the executed one."""
        self._verdicts[msg.plan_sha256] = msg
        v = msg.verified
        if v.points:
            t = np.array([p.t_s for p in v.points], dtype=float)
            q = np.degrees(np.array([list(p.positions_rad) for p in v.points], dtype=float))
            for j, name in enumerate(v.joint_names):
                entity = f"{bp.PLAN_VERIFIED}/{bp.part(name)}"
                rr.log(entity, rr.SeriesLines(names=[f"{name} verified (twin)"], widths=[2.0],
                                              colors=[bp.TWIN_SOURCES["verified"]]), static=True)
                rr.send_columns(entity, indexes=[rr.TimeColumn("plan_time", duration=t)],
                                columns=rr.Scalars.columns(scalars=q[:, j]))
        skill = f", skill `{msg.skill.name}`" if msg.skill.name else ""
        head = (f"### plan `{msg.plan_name}`{skill}: **{'APPROVED' if msg.approved else 'REJECTED'}** by the twin\n\n"
                f"- digest `{msg.plan_sha256[:16]}`, {msg.plan_duration_s:.1f} s verified in "
                f"{msg.verify_s * 1000:.0f} ms against robot `{msg.robot}`, task `{msg.task}`\n"
                f"- final wheel {math.degrees(msg.final_wheel_rad):.2f} deg (target "
                f"{math.degrees(msg.wheel_target_rad):g}), worst l_l + l_r {msg.max_palm_dist_m * 1000:.1f} mm\n\n"
                "| check | result |\n|---|---|\n")
        rows = [f"| {c.check} | {'ok' if c.passed else '**' + '; '.join(c.reasons) + '**'} |" for c in msg.checks]
        self.canvas.text("gate", meta.stamp_ns, head + "\n".join(rows))
        self.canvas.event(meta.stamp_ns, f"twin {'approved' if msg.approved else 'REJECTED'} plan {msg.plan_name!r}{skill}"
                                         + ("" if msg.approved else ": " + "; ".join(msg.reasons)),
                          "INFO" if msg.approved else "WARN")

    def watch(self, msg, meta: Meta) -> None:
        wall = msg.feedback_unix_ns or meta.stamp_ns
        if msg.divergence_rad:
            self.series.add(bp.WATCH_DIVERGENCE, ("largest", "tolerance"), wall,
                            [math.degrees(max(msg.divergence_rad)), math.degrees(msg.tolerance_rad)])
        if msg.state == "diverged":
            self.canvas.event(wall, msg.reason, "ERROR")

    def actuator_status(self, msg, meta: Meta) -> None:
        """The drives begin a plan (plan_time 0 of the executed path, the plan proper, after the ramp) or leave it."""
        wall = meta.stamp_ns
        if msg.mode == "plan" and self._playing is None:
            self._playing = wall
            skill = f" (skill {msg.skill})" if msg.skill else ""
            self.canvas.mark_phase(wall, PHASE_PLAYBACK, msg.plan, f"the drives play plan `{msg.plan}`{skill}")
            self._plan_on_wall_time(msg.plan, wall)
        elif msg.mode != "plan":
            self._playing = None

    def actuator_feedback(self, msg, meta: Meta) -> None:
        """While a plan plays: the drives' actual positions on plan_time too, beside what was verified
        (RobotView has drawn the same message first, and refused a position that is not finite)."""
        if self._playing is not None and self._executed_every.due(meta.stamp_ns):
            self.canvas.at(meta.stamp_ns)
            t = (meta.stamp_ns - self._playing) / 1e9
            for j in msg.joints:
                entity = f"{bp.PLAN_EXECUTED}/{bp.part(j.name)}"
                if entity not in self._executed_named:
                    self._executed_named.add(entity)
                    rr.log(entity, rr.SeriesLines(names=[f"{j.name} executed"], colors=[bp.color("actual")]),
                           static=True)
                rr.set_time("plan_time", duration=t)
                rr.log(entity, rr.Scalars(math.degrees(j.position)))

    def _plan_on_wall_time(self, name: str, start_ns: int) -> None:
        """The candidate on wall_time too, from the moment the drives begin it: beside what they did
        at that moment (the executed path and the joint plots), on the default timeline."""
        if name not in self._plans:
            return
        t, names, q = self._plans[name]
        wall = np.asarray(start_ns + np.round(t * 1e9).astype(np.int64), dtype="datetime64[ns]")
        for j, joint in enumerate(names):
            rr.send_columns(f"{bp.PLAN_CANDIDATE}/{bp.part(joint)}", indexes=[rr.TimeColumn("wall_time", timestamp=wall)],
                            columns=rr.Scalars.columns(scalars=q[:, j]))


class DrivesView:
    """The actuator's panel and its figures (lateness, misses, tracking error), e-stops, CAN frames."""

    def __init__(self, canvas: Canvas) -> None:
        self.canvas, self.series = canvas, canvas.series

    def status(self, msg, meta: Meta) -> None:
        wall = meta.stamp_ns
        self.series.add(bp.ACTUATOR_LATENESS, ("median", "p99"), wall, [msg.lateness_median_us, msg.lateness_p99_us])
        self.series.add(bp.ACTUATOR_MISSES, ("late cycles", "deadline misses"), wall,
                        [float(msg.late_cycles), float(msg.deadline_misses)])
        self.series.add(bp.TRACKING_ERROR, ("max",), wall, [math.degrees(msg.tracking_error_max_rad)])
        rows = ["| node | joint | state | fault | position (deg) | following error (deg) |",
                "|---|---|---|---|---|---|"]
        for d in msg.drives:
            fault = f"**0x{d.error_code:04X}** {d.error_text}" if d.fault else "-"
            rows.append(f"| {d.node_id} | {d.joint} | {d.state} | {fault} "
                        f"| {math.degrees(d.position_rad):.2f} | {math.degrees(d.following_error_rad):.3f} |")
        estop = " **E-STOP ENGAGED**" if msg.estop else ""
        self.canvas.text("actuator", wall, "\n".join([
            f"### drives on `{msg.interface}`: mode **{msg.mode}**{estop}" + (f" ({msg.reason})" if msg.reason else ""), "",
            f"- {msg.cycles} cycles of {1e3 * msg.sync_period_s:g} ms, {msg.late_cycles} late (>1 ms), "
            f"**{msg.deadline_misses} deadline misses**, lateness median {msg.lateness_median_us:.0f} us, "
            f"p99 {msg.lateness_p99_us:.0f} us, max {msg.lateness_max_us:.0f} us",
            f"- plan `{msg.plan or '-'}`: {msg.plans_done} done, {msg.plans_rejected} rejected "
            f"({msg.last_rejection or '-'}); plan to first set-point {msg.plan_to_first_setpoint_ms:.1f} ms",
            f"- set-points clamped {msg.setpoints_clamped}, mirror samples rejected {msg.samples_rejected}, "
            f"watchdog holds {msg.watchdog_holds}; max tracking error {math.degrees(msg.tracking_error_max_rad):.3f} deg",
            f"- CAN frames sent {msg.frames_sent}, received {msg.frames_received}", "",
            *rows]))

    def estop(self, msg, meta: Meta) -> None:
        if msg.engage:   # a release on this key is refused by the actuator, so it is none here either
            self.canvas.event(meta.stamp_ns, f"E-STOP ENGAGED: {msg.reason}", "ERROR")

    def estop_release(self, msg, meta: Meta) -> None:
        self.canvas.event(meta.stamp_ns, f"e-stop released by an operator: {msg.reason}", "WARN")

    def can_frames(self, msg, meta: Meta) -> None:
        rx = sum(1 for f in msg.frames if f.is_rx)
        self.series.add(bp.CAN_FRAMES, ("tx", "rx"), meta.stamp_ns, [len(msg.frames) - rx, rx])


class StatusView:
    """Every service's status panel, the run summary, access control's refusals, the logs, and the clocks."""

    def __init__(self, canvas: Canvas) -> None:
        self.canvas, self.series = canvas, canvas.series
        self._denials_seen: set[tuple[str, str, str, str]] = set()   # audit refusals already drawn
        self._handshakes_seen = 0

    def log(self, msg, meta: Meta) -> None:
        wall = msg.timestamp.ToNanoseconds() if msg.HasField("timestamp") else meta.stamp_ns
        self.canvas.at(wall or meta.stamp_ns)
        rr.log(f"/logs/{bp.part(msg.name or meta.key.rsplit('/', 1)[-1])}",
               rr.TextLog(msg.message, level=_RERUN_LEVEL.get(int(msg.level), "INFO")))

    def service(self, msg, meta: Meta) -> None:
        service = msg.service or meta.key.split("/")[1]
        counters = "\n".join(f"- {k}: {v}" for k, v in sorted(msg.counters.items()))
        self.canvas.text(bp.part(service), meta.stamp_ns, f"### {service}: {msg.state}\n\n{msg.message}\n\n{counters}")

    def run_summary(self, msg, meta: Meta) -> None:
        rows = "\n".join(f"| {k} | {v} |" for k, v in sorted(msg.fields.items()))
        self.canvas.text("run", meta.stamp_ns, f"### run summary\n\n| field | value |\n|---|---|\n{rows}")
        self.canvas.event(meta.stamp_ns, "run finished: " + ", ".join(f"{k}={v}" for k, v in sorted(msg.fields.items())))

    def audit(self, msg, meta: Meta) -> None:
        """Each new refusal once, as an event: who tried what, where (the counts are in the status)."""
        for d in msg.denials:
            k = (d.identity, d.action, d.key, d.via)
            if k not in self._denials_seen:
                self._denials_seen.add(k)
                self.canvas.event(meta.stamp_ns, f"access control refused {d.identity!r}: {d.action} on {d.key} "
                                                 f"(via {d.via})", "WARN")
        if msg.handshakes_refused > self._handshakes_seen:
            self._handshakes_seen = msg.handshakes_refused
            self.canvas.event(meta.stamp_ns, f"TLS handshake refused ({msg.handshakes_refused} so far): "
                                             f"{msg.last_handshake_error}", "WARN")

    def clock(self, msg, meta: Meta) -> None:
        """One process's clock (tsc/clock/offset/<service>): its offset to the reference and the offset's
        uncertainty, a series each per process, on its stamp (bus time). Unmeasured: the offset it still
        applies, and a break in the uncertainty's line (there is none to draw); the reference: 0 and 0."""
        if not self.canvas.clocks:
            self.canvas.clocks = True
            self.canvas.send_blueprint()
        service = msg.service or meta.key.rsplit("/", 1)[-1]
        self.series.add(bp.clock_series(bp.CLOCK_OFFSET, service), (service,), meta.stamp_ns, [msg.offset_ns / 1e6])
        self.series.add(bp.clock_series(bp.CLOCK_UNCERTAINTY, service), (service,), meta.stamp_ns,
                        [math.nan if msg.state == "unmeasured" else msg.uncertainty_ns / 1e6])
