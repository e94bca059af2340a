"""The Rerun layout made for tsc-twin, and the entity paths it expects.

Left: the 3D twin (with the demonstrator's ghost, or the drives' commanded vs actual poses, one tab
each) above the status panels, the first of which is the colour key. Right: tabs of time series on
the shared `wall_time` timeline (the twin's plots also carry `sim_time`), every one of which has
data on it: per joint shelf / twin / command / actual with the joint's limits, the task (wheel
angle per twin source vs target, palm distances l_l and l_r), every reward term and episode returns
(named by variant and seed), device figures (across hosts, each process's clock offset too), and the
plan and demonstrations as they happened.
Phases (demonstration, training, verification, playback) are marked on `/logs/phases`, so the
time panel shows them as events on every timeline.

One colour per role (`ROLES`) in every view, 3D copies and plots alike. Entity paths are built
only by the functions below, so the blueprint, the views that draw (`services/viewer/views.py`) and
the checks (`services/viewer/inspect.py`) agree.
"""
from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

from twin.robot import BHR_JOINTS

WORLD = "/world"
TWIN, GHOST, DRIVES_COMMAND, DRIVES_ACTUAL = "/world/twin", "/world/ghost", "/world/drives/command", "/world/drives/actual"
REWARD_TERMS = ("r_o", "r_d", "r_p", "r1", "r2", "r3")
STATUS_PANELS = ("twin", "gate", "sim", "actuator", "shelf", "recorder", "run", "viewer")
KEY = "/status/key"            # the colour key, first of the status tabs

# One colour per role, everywhere: (RGB, what it is). A joint plot's series, the 3D copies of the
# robot, the wheel's target and the joint limits all take theirs from here, and KEY names them.
ROLES: dict[str, tuple[tuple[int, int, int], str]] = {
    "twin": ((235, 235, 235), "the twin (MuJoCo): what it mirrors, verifies or predicts"),
    "shelf": ((80, 160, 255), "the demonstration: the shelf's filtered angles, the ghost in 3D"),
    "shelf_raw": ((150, 200, 255), "the shelf's calibrated, unfiltered angles"),
    "command": ((255, 170, 40), "set-points sent to the drives"),
    "actual": ((60, 200, 90), "the drives' actual positions"),
    "target": ((230, 60, 60), "a target: the wheel's, the twin's watch tolerance"),
    "limits": ((120, 120, 120), "joint limits (robot config, Table 3)"),
}
# The twin's task series per source (TwinTask.mode): one line each, never one series fed by two twins.
TWIN_SOURCES = {"mirror": (235, 235, 235), "verified": (190, 120, 255), "watch": (255, 230, 90),
                "lockstep": (120, 220, 220)}


def color(role: str) -> tuple[int, int, int]:
    return ROLES[role][0]


def part(name: str) -> str:
    return rr.escape_entity_path_part(name)


def joint_series(joint: str, source: str) -> str:
    """source: shelf_raw | shelf | twin | command | actual | limits"""
    return f"/plots/joint/{part(joint)}/{source}"


def task_series(quantity: str, source: str) -> str:
    """quantity: WHEEL or PALMS; source: a TwinTask.mode (mirror, verified, watch, lockstep) or target"""
    return f"{quantity}/{part(source)}"


def agent_label(variant: str, seed: int | None, agent: int) -> str:
    """How a learner agent is named on plots: `tsc seed 3`; `agent 0` where the learner said neither."""
    if variant or seed is not None:
        return f"{variant or 'agent'} seed {seed if seed is not None else agent}"
    return f"agent {agent}"


def reward_series(origin: str, term: str) -> str:
    """origin: `twin` (tsc/twin/task) or `learner/a<agent>` (tsc/learner/step)"""
    return f"/plots/reward/{origin}/{part(term)}"


TASK_POINTS = "/world/task/points"      # exp1: fingertip C and target T_i (x, y, 0)
WHEEL = "/plots/task/wheel_deg"          # /<source>: wheel; /target
PALMS = "/plots/task/palm_dist_m"        # /<source>: [l_l, l_r]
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
PHASES = "/logs/phases"                   # demonstration, training, verification, playback: when each began
PLAN_CANDIDATE = "/plots/plan/candidate"   # /<joint>, on plan_time (and on wall_time from its arrival)
PLAN_VERIFIED = "/plots/plan/verified"     # the twin's joints at each plan point (its verdict)
PLAN_EXECUTED = "/plots/plan/executed"     # the drives' feedback while the plan plays
WATCH_DIVERGENCE = "/plots/watch/divergence_deg"   # [largest, tolerance]
CLOCK_OFFSET = "/plots/clocks/offset_ms"            # /<service>: its offset to the reference (tsc/clock/offset/*)
CLOCK_UNCERTAINTY = "/plots/clocks/uncertainty_ms"  # /<service>: how far that offset may be off


def clock_series(quantity: str, service: str) -> str:
    """quantity: CLOCK_OFFSET or CLOCK_UNCERTAINTY; one entity per process that measures its clock."""
    return f"{quantity}/{part(service)}"


def status(panel: str) -> str:
    return f"/status/{panel}"


def key_markdown() -> str:
    """The colour key panel: every role's colour, in the words the plots use."""
    rows = [f"| `#{r:02x}{g:02x}{b:02x}` | **{role}** | {what} |" for role, ((r, g, b), what) in ROLES.items()]
    rows += [f"| `#{r:02x}{g:02x}{b:02x}` | **twin ({src})** | the task plots' twin series in mode {src} |"
             for src, (r, g, b) in TWIN_SOURCES.items()]
    return "### colour key\n\n| colour | role | what |\n|---|---|---|\n" + "\n".join(rows)


# Framed on both arms and the wheel: from in front of the robot (it faces +x), a little to its
# right and above, looking between the shoulders (x 0, y +-0.15) and the wheel (x 0.38, z -0.24).
EYE = rrb.EyeControls3D(position=[1.35, -0.4, 0.35], look_target=[0.15, 0.0, -0.15], eye_up=[0.0, 0.0, 1.0])


# The whole run on every plot: Rerun's default x range follows the time cursor, which on a finished
# run hides its first minutes (the demonstration, the training).
WHOLE_RUN = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                  end=rrb.TimeRangeBoundary.infinite()))


def series_view(**kw) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(axis_x=WHOLE_RUN, **kw)


THREE_D_TABS = ("twin + demonstrator ghost", "drives: command vs actual", "twin vs drives (actual)")
PLOT_TABS = ("joints: shelf raw / shelf / twin / command / actual", "task", "rewards", "devices", "plan & demos")


def make_blueprint(joints: list[str] | tuple[str, ...] = BHR_JOINTS, fingertip: bool = False,
                   active: tuple[str | None, str | None, str | None] = (None, None, None),
                   side_panels: bool = True, clocks: bool = False) -> rrb.Blueprint:
    """fingertip: show exp1's fingertip plot (only a run whose twin reports a fingertip has one).
    clocks: show each process's clock offset and its uncertainty among the devices (only a run across
    hosts measures clocks, services/clock.py; on one host there is one clock and nothing to plot).
    active: the tab shown first in the 3D, status and plot tab groups (by name; None: the first),
    which is how `services.viewer.screenshots` walks every tab. side_panels: False collapses the
    blueprint and selection panels (a picture of the views, not of the viewer's chrome)."""
    status_names = ("key", *STATUS_PANELS, "logs")
    # Rerun finds an active tab by index (a name only matches views, not containers).
    tab3d, tab_status, tab_plots = (None if name is None else names.index(name) for name, names in
                                    zip(active, (THREE_D_TABS, status_names, PLOT_TABS)))
    # The key panel names each series' colour, so a joint plot's legend would only cover the data.
    joint_views = [series_view(origin=f"/plots/joint/{part(j)}", name=f"{j} (deg)",
                                      plot_legend=rrb.PlotLegend(visible=False)) for j in joints]
    three_d = rrb.Tabs(
        rrb.Spatial3DView(name=THREE_D_TABS[0], origin=WORLD, eye_controls=EYE,
                          contents=[f"{TWIN}/**", f"{GHOST}/**", "/world/task/**"]),
        rrb.Spatial3DView(name=THREE_D_TABS[1], origin=WORLD, eye_controls=EYE,
                          contents=[f"{DRIVES_COMMAND}/**", f"{DRIVES_ACTUAL}/**"]),
        rrb.Spatial3DView(name=THREE_D_TABS[2], origin=WORLD, eye_controls=EYE,
                          contents=[f"{TWIN}/**", f"{DRIVES_ACTUAL}/**"]),
        active_tab=tab3d,
    )
    status_tabs = rrb.Tabs(
        rrb.TextDocumentView(origin=KEY, name="key"),
        *[rrb.TextDocumentView(origin=status(p), name=p) for p in STATUS_PANELS],
        rrb.TextLogView(origin="/logs", name="logs"),
        active_tab=tab_status,
    )
    task = [series_view(origin=WHEEL, name="wheel angle per twin vs target (deg)",
                               plot_legend=rrb.Corner2D.LeftTop),
            series_view(origin=PALMS, name="palm distances l_l, l_r per twin (m)",
                               plot_legend=rrb.Corner2D.LeftTop)]
    if fingertip:
        task.append(series_view(origin=FINGERTIP, name="fingertip vs target (m)"))
    plots = rrb.Tabs(
        rrb.Grid(*joint_views, name=PLOT_TABS[0]),
        rrb.Vertical(*task, name=PLOT_TABS[1]),
        rrb.Grid(
            series_view(origin="/plots/reward/twin", name="reward terms (twin)"),
            series_view(origin="/plots/reward/learner", name="reward terms (learner)"),
            series_view(origin=EPISODE_RETURN, name="episode returns"),
            series_view(origin=LEARNER_LOSS, name="critic / actor loss"),
            name=PLOT_TABS[2]),
        rrb.Grid(
            series_view(origin=SHELF_RAW, name="shelf raw A/D counts"),
            series_view(origin=SHELF_HEALTH, name="shelf rate / gaps"),
            series_view(origin=ACTUATOR_LATENESS, name="drive cycle lateness (us)"),
            series_view(origin=ACTUATOR_MISSES, name="deadline misses"),
            series_view(origin=TRACKING_ERROR, name="tracking error (deg)"),
            series_view(origin=CAN_FRAMES, name="CAN frames per cycle"),
            *([series_view(origin=CLOCK_OFFSET, name="clock offset to the reference, per process (ms)"),
               series_view(origin=CLOCK_UNCERTAINTY, name="clock offset's uncertainty, per process (ms)")]
              if clocks else []),
            name=PLOT_TABS[3]),
        rrb.Vertical(
            series_view(origin="/plots/plan", name="plan: candidate / verified by the twin / executed "
                                                          "(deg; on plan_time: overlaid from t = 0)"),
            series_view(origin=WATCH_DIVERGENCE, name="the twin's watch: drives vs prediction (deg)"),
            series_view(origin="/plots/demo", name="demonstrations (deg; on demo_time: from the take's start)"),
            name=PLOT_TABS[4]),
        active_tab=tab_plots,
    )
    side = [] if side_panels else [rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed")]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(three_d, status_tabs, row_shares=[3, 2]), plots, column_shares=[2, 3]),
        rrb.TimePanel(timeline="wall_time", state="expanded" if side_panels else "collapsed"),
        *side,
        collapse_panels=False,
    )
