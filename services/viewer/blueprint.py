"""The Rerun layout made for tsc-twin, and the entity paths it expects.

Left: the 3D twin (with the demonstrator's ghost, or the drives' commanded vs actual poses, one tab
each) above the status panels. Right: tabs of time series on the shared `wall_time` timeline (the
twin's plots also carry `sim_time`): per joint shelf / twin / command / actual, the task (wheel
angle vs target, palm distances l_l and l_r), every reward term and episode returns, device
figures. Entity paths are built only by the functions below, so the blueprint, the logger
(`services/viewer/recording.py`) and the checks (`services/viewer/inspect.py`) agree.
"""
from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

from twin.robot import BHR_JOINTS

WORLD = "/world"
TWIN, GHOST, DRIVES_COMMAND, DRIVES_ACTUAL = "/world/twin", "/world/ghost", "/world/drives/command", "/world/drives/actual"
REWARD_TERMS = ("r_o", "r_d", "r_p", "r1", "r2", "r3")
STATUS_PANELS = ("twin", "gate", "sim", "actuator", "shelf", "recorder", "run", "viewer")


def part(name: str) -> str:
    return rr.escape_entity_path_part(name)


def joint_series(joint: str, source: str) -> str:
    """source: shelf_raw | shelf | twin | command | actual"""
    return f"/plots/joint/{part(joint)}/{source}"


def reward_series(origin: str, term: str) -> str:
    """origin: `twin` (tsc/twin/task) or `learner/a<agent>` (tsc/learner/step)"""
    return f"/plots/reward/{origin}/{part(term)}"


TASK_POINTS = "/world/task/points"      # exp1: fingertip C and target T_i (x, y, 0)
WHEEL = "/plots/task/wheel_deg"          # [wheel, target]
PALMS = "/plots/task/palm_dist_m"        # [l_l, l_r]
FINGERTIP = "/plots/task/fingertip_m"    # [x, y, target x, target y] (exp1)
SHELF_RAW = "/plots/shelf/raw_counts"
EPISODE_RETURN = "/plots/episode/return"  # /a<agent>
LEARNER_LOSS = "/plots/learner/loss"      # /a<agent>
CAN_FRAMES = "/plots/devices/can_frames"
ACTUATOR_LATENESS = "/plots/devices/actuator_lateness_us"
ACTUATOR_MISSES = "/plots/devices/actuator_deadline_misses"
SHELF_HEALTH = "/plots/devices/shelf"     # [rate_hz, gaps]
TRACKING_ERROR = "/plots/devices/tracking_error_deg"
EVENTS = "/logs/events"
PLAN_CANDIDATE = "/plots/plan/candidate"   # /<joint>, on plan_time
PLAN_VERIFIED = "/plots/plan/verified"     # the twin's joints at each plan point (its verdict)
PLAN_EXECUTED = "/plots/plan/executed"     # the drives' feedback while the plan plays
WATCH_DIVERGENCE = "/plots/watch/divergence_deg"   # [largest, tolerance]


def status(panel: str) -> str:
    return f"/status/{panel}"


def make_blueprint(joints: list[str] | tuple[str, ...] = BHR_JOINTS) -> rrb.Blueprint:
    joint_views = [rrb.TimeSeriesView(origin=f"/plots/joint/{part(j)}", name=f"{j} (deg)") for j in joints]
    three_d = rrb.Tabs(
        rrb.Spatial3DView(name="twin + demonstrator ghost", origin=WORLD,
                          contents=[f"{TWIN}/**", f"{GHOST}/**", "/world/task/**"]),
        rrb.Spatial3DView(name="drives: command vs actual", origin=WORLD,
                          contents=[f"{DRIVES_COMMAND}/**", f"{DRIVES_ACTUAL}/**"]),
        rrb.Spatial3DView(name="twin vs drives (actual)", origin=WORLD,
                          contents=[f"{TWIN}/**", f"{DRIVES_ACTUAL}/**"]),
    )
    status_tabs = rrb.Tabs(
        *[rrb.TextDocumentView(origin=status(p), name=p) for p in STATUS_PANELS],
        rrb.TextLogView(origin="/logs", name="logs"),
    )
    plots = rrb.Tabs(
        rrb.Grid(*joint_views, name="joints: shelf raw / shelf / twin / command / actual"),
        rrb.Vertical(
            rrb.TimeSeriesView(origin=WHEEL, name="wheel angle vs target (deg)"),
            rrb.TimeSeriesView(origin=PALMS, name="palm distances l_l, l_r (m)"),
            rrb.TimeSeriesView(origin=FINGERTIP, name="fingertip vs target (m)"),
            name="task"),
        rrb.Grid(
            rrb.TimeSeriesView(origin="/plots/reward/twin", name="reward terms (twin)"),
            rrb.TimeSeriesView(origin="/plots/reward/learner", name="reward terms (learner)"),
            rrb.TimeSeriesView(origin=EPISODE_RETURN, name="episode returns"),
            rrb.TimeSeriesView(origin=LEARNER_LOSS, name="critic / actor loss"),
            name="rewards"),
        rrb.Grid(
            rrb.TimeSeriesView(origin=SHELF_RAW, name="shelf raw A/D counts"),
            rrb.TimeSeriesView(origin=SHELF_HEALTH, name="shelf rate / gaps"),
            rrb.TimeSeriesView(origin=ACTUATOR_LATENESS, name="drive cycle lateness (us)"),
            rrb.TimeSeriesView(origin=ACTUATOR_MISSES, name="deadline misses"),
            rrb.TimeSeriesView(origin=TRACKING_ERROR, name="tracking error (deg)"),
            rrb.TimeSeriesView(origin=CAN_FRAMES, name="CAN frames per cycle"),
            name="devices"),
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/plots/plan", name="plan: candidate / verified by the twin / executed "
                                                          "(deg, on plan_time)"),
            rrb.TimeSeriesView(origin=WATCH_DIVERGENCE, name="the twin's watch: drives vs prediction (deg)"),
            rrb.TimeSeriesView(origin="/plots/demo", name="demonstrations (deg, on demo_time)"),
            name="plan & demos"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(three_d, status_tabs, row_shares=[3, 2]), plots, column_shares=[2, 3]),
        rrb.TimePanel(timeline="wall_time"),
        collapse_panels=False,
    )
