"""The Rerun viewer: offline from MCAP, live from the bus, replayed under a prefix, bad input.

Every test runs the viewer as a real process and checks its .rrd with the real `rerun` CLI
(`rrd verify`, `rrd print`) through services.viewer.inspect.
"""
from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from conftest import wait_matched, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.viewer import inspect as rrd
from services.viewer.geometry import Kinematics, from_mujoco, from_scene_update, load_models
from services.viewer.recording import Rejected, decode
from bench.synthetic import MJCF, Run, scene_update, write_mcap, write_model
from twin import bhr
from twin.recording import read_messages, scan
from twin.robot import BHR_JOINTS, TABLE3_LIMITS_DEG

REWARD_TERMS = ("r_o", "r_d", "r_p", "r1", "r2", "r3")
RERUN = str(Path(sys.executable).with_name("rerun"))
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def rerun_home(tmp_path_factory):
    """A private Rerun config/data home with analytics off, for the CLI and the SDK alike."""
    home = tmp_path_factory.mktemp("rerun-home")
    env = {"XDG_CONFIG_HOME": str(home / "config"), "XDG_DATA_HOME": str(home / "data")}
    subprocess.run([RERUN, "analytics", "disable"], env=dict(os.environ, **env), capture_output=True, check=True)
    return env


@pytest.fixture(autouse=True)
def _rerun_env(rerun_home, monkeypatch):
    for k, v in rerun_home.items():
        monkeypatch.setenv(k, v)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return write_model(tmp_path_factory.mktemp("model") / "bhr_test.xml")


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, int]:
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    return path, write_mcap(path, Run(seconds=2.0).messages())


def wait_exit(proc, timeout=180.0) -> int:   # a bound, not a pause: a busy machine makes 6 s into 60
    proc.proc.wait(timeout)
    return proc.proc.returncode


def data_entities(path: Path) -> set[str]:
    return set(rrd.entities(path))


# ---- pieces ----------------------------------------------------------------------------

def test_scene_update_geoms_match_the_mujoco_model():
    model = mujoco.MjModel.from_xml_string(MJCF)
    direct = from_mujoco(model)
    via_scene = from_scene_update(scene_update(direct, 0))
    assert set(via_scene) == set(direct)
    trunk = {g.kind: g for g in via_scene["trunk"]}
    assert set(trunk) == {"box", "mesh"}
    np.testing.assert_allclose(trunk["box"].size, [0.08, 0.15, 0.25])  # half sizes survive the round trip
    assert trunk["mesh"].faces.shape == (4, 3)  # the inline tetrahedron's 4 faces (MuJoCo's convex hull)
    # A capsule crosses foxglove as a cylinder plus two end spheres of its radius, and is merged back.
    raw = scene_update(direct, 0).entities
    arm_entity = next(e for e in raw if e.frame_id == "l_upper_arm")
    assert (len(arm_entity.cylinders), len(arm_entity.spheres)) == (1, 2)
    arm = via_scene["l_upper_arm"]
    assert [g.kind for g in arm] == ["capsule"]
    np.testing.assert_allclose(arm[0].size, [0.035, math.hypot(0.2, 0.1) / 2], rtol=1e-6)
    np.testing.assert_allclose(arm[0].pos, direct["l_upper_arm"][0].pos, atol=1e-9)
    wheel = {g.kind for g in via_scene["wheel"]}
    assert wheel == {"cylinder", "ellipsoid"}


def test_ghost_kinematics_reproduce_the_twin_transforms(model_path):
    """The ghost is posed by FK of the MJCF: at the twin's angles it must sit exactly on the twin."""
    run = Run(seconds=1.0)
    kin = Kinematics.load(model_path)
    q = np.radians([12, 4, 35, -8, 6, 20])
    tf = run._tf(0, q, 0.0)
    poses = kin.poses(run.joints, q)
    for t in tf.transforms:
        pos, quat = poses[t.child_frame_id]
        np.testing.assert_allclose(pos, [t.translation.x, t.translation.y, t.translation.z], atol=1e-9)
        assert abs(abs(np.dot(quat, [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w])) - 1) < 1e-9
    assert kin.arm_bodies() == {"l_upper_arm", "l_forearm", "l_palm", "r_upper_arm", "r_forearm", "r_palm"}


def test_twin_models_load_for_the_ghost():
    kins = load_models("auto")
    assert [k.path for k in kins] == ["twin.bhr", "twin.planar"]
    bhr_kin, planar_kin = kins
    assert bhr_kin.knows(["l_shoulder_pitch"]) and not bhr_kin.knows(["theta_o"])
    moved = bhr_kin.poses(["l_elbow_pitch"], [0.5])
    still = bhr_kin.poses(["l_elbow_pitch"], [0.0])
    # The elbow turns the forearm about its own origin: its orientation changes, the upper arm's does not.
    assert not np.allclose(moved["l_forearm"][1], still["l_forearm"][1])
    np.testing.assert_allclose(moved["l_upper_arm"][1], still["l_upper_arm"][1])
    assert planar_kin.knows(["theta_o"])   # exp1's arm, for its ghost
    assert planar_kin.arm_bodies() >= {"upper_arm", "forearm", "hand"}


def test_offline_with_the_sims_own_scene_and_the_real_twin(start_service, tmp_path):
    """The sim's twin/foxglove.py messages of the real BHR model, drawn with the ghost from twin.bhr."""
    mcap, out = tmp_path / "bhr.mcap", tmp_path / "bhr.rrd"
    write_mcap(mcap, Run(seconds=1.0, mjcf=bhr.mjcf(bhr.BHRConfig()), sim_messages=True).messages())
    p = start_service("services.viewer", "--mcap", str(mcap), "--save", str(out))
    assert wait_exit(p) == 0, p.output()
    assert "0 rejected, 0 undrawable" in p.output()
    assert rrd.check(out) == []
    ents = rrd.entities(out)
    assert "/world/twin/l_upper_arm/geom/capsule" in ents      # capsules merged back from cylinder + spheres
    assert "/world/twin/world/geom/box" in ents                # the chest: a static body, in the world frame
    assert "/world/ghost/l_forearm/geom/capsule" in ents       # ghost from twin.bhr's MJCF
    assert "/world/ghost/wheel" not in ents                    # the wheel is not part of the arm copies


def test_every_registered_stream_is_drawn_and_synthesised():
    """A topic added to schemas/topics.py must get a drawing here (and a place in the synthetic run)."""
    from schemas import topics
    from services.viewer.recording import TwinRecording
    import rerun as rr
    rr.init("test_viewer_handlers", spawn=False)
    rr.memory_recording()
    handlers = TwinRecording().handlers
    synthesised = {topics.topic(k).key for k, _, _ in Run(seconds=1.0).messages()}
    for t in topics.TOPICS:
        assert t.key in handlers or t.msg is tsc.ServiceStatus, f"{t.key}: no view draws it (services/viewer/recording.py)"
        assert t.key in synthesised or t.key == "tsc/viewer/status", f"{t.key}: not in bench/synthetic.py"


def test_each_copy_is_posed_by_the_model_that_knows_its_joints():
    """exp1's planar arm and exp2's BHR arms: the ghost picks its model from the joint names it gets."""
    import rerun as rr
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from services.bus import Meta
    from services.viewer.recording import TwinRecording
    kins = load_models("auto")
    rr.init("test_viewer_models", spawn=False)
    rr.memory_recording()
    rec = TwinRecording(kins)
    for names, model in ((["theta_o", "theta_a", "theta_b"], "twin.planar"), (["l_elbow_pitch"], "twin.bhr")):
        msg = JointStates()
        for n in names:
            msg.joints.add(name=n, position=0.1)
        assert rec.ingest("tsc/shelf/joints", msg.SerializeToString(), Meta("tsc/shelf/joints", -1, 1, 1))
        rec.flush()
        assert rec.robot.layers["ghost"].kin.path == model
    task = tsc.TwinTask(fingertip_x=0.1, fingertip_y=0.2, target_x=0.1, target_y=0.21, track_point=2)
    assert rec.ingest("tsc/twin/task", task.SerializeToString(), Meta("tsc/twin/task", -1, 2, 2))
    assert rec.counters()["undrawable"] == 0


def test_a_silent_twin_source_gets_its_line_broken_not_drawn_across(tmp_path):
    """The mirror pauses while the drives play: its wheel line ends at its last point (a NaN row just
    after it) instead of a straight line across the silence; a source that keeps going gets no NaN."""
    import rerun as rr
    from services.bus import Meta
    from services.viewer.recording import TwinRecording
    from services.viewer.views import TASK_GAP_NS
    out = tmp_path / "gap.rrd"
    stream = rr.RecordingStream("test_viewer_gap")
    stream.save(str(out))
    t0, dt = int(1.8e18), 125_000_000
    mirror = [t0 + k * dt for k in range(8)]
    mirror += [mirror[-1] + TASK_GAP_NS + 4_000_000_000 + k * dt for k in range(4)]
    steady = list(range(t0, mirror[-1] + 1, dt))
    events = sorted([(t, "mirror") for t in mirror] + [(t, "lockstep") for t in steady])
    with stream:
        rec = TwinRecording()
        for k, (t, mode) in enumerate(events):
            m = tsc.TwinTask(mode=mode, wheel_rad=0.01 * k, wheel_target_rad=0.5)
            assert rec.ingest("tsc/twin/task", m.SerializeToString(), Meta("tsc/twin/task", -1, t, t))
        rec.flush()
    stream.flush()
    del stream
    rows = rrd.rows(out, "/plots/task/wheel_deg/mirror", "Scalars:scalars")
    assert [t for t, [v] in rows if math.isnan(v)] == [mirror[7] + 1]
    assert [t for t, [v] in rows if not math.isnan(v)] == mirror
    steady_rows = rrd.rows(out, "/plots/task/wheel_deg/lockstep", "Scalars:scalars")
    assert [t for t, _ in steady_rows] == steady and not any(math.isnan(v) for _, [v] in steady_rows)


def test_decode_rejects_garbage_and_unknown_keys():
    with pytest.raises(Rejected, match="does not decode"):
        decode("tsc/twin/task", b"\xff\xff\xff\xff")
    with pytest.raises(Rejected, match="not a registered topic"):
        decode("tsc/nope/x", b"")
    spec, msg = decode("replay/tsc/twin/task".split("/", 1)[1], tsc.TwinTask(wheel_rad=0.5).SerializeToString())
    assert spec.key == "tsc/twin/task" and msg.wheel_rad == 0.5


def test_help_explains_every_flag():
    out = subprocess.run([sys.executable, "-m", "services.viewer", "--help"], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parent.parent, timeout=60).stdout
    for flag in ("--mcap", "--prefix", "--model", "--save", "--serve", "--spawn", "--web-port", "--grpc-port",
                 "--pose-hz", "--flush-s", "--duration", "--exit-on-summary", "--zenoh-port", "--recording-id",
                 "--nice", "--stop-timeout-s", "--max-lag-s", "--keep-every-s", "--max-backlog"):
        assert flag in out, flag


# ---- offline ---------------------------------------------------------------------------

def viewer_output(p) -> dict[str, int]:
    """The counts of the viewer's last line: drew N messages (R rejected, U undrawable, G gaps[, D dropped])."""
    line = p.output().split("viewer: drew ")[-1].split("\n")[0]
    counts = {"received": int(line.split(" ")[0])}
    for value, name in re.findall(r"(\d+) (rejected|undrawable|gaps|dropped)", line):
        counts[name] = int(value)
    return counts


def recorded(mcap: Path, key: str) -> list[tuple[int, object]]:
    """(publish stamp, decoded message) of every `key` message in a recording."""
    msg_type = topics.topic(key).msg
    return [(m.publish_time, msg_type.FromString(m.data)) for m in read_messages(mcap) if m.key == key]


@pytest.fixture(scope="module")
def offline_rrd(recording, model_path, rerun_home, tmp_path_factory) -> Path:
    """The viewer run offline once on the module's recording: the .rrd several tests read."""
    mcap, n = recording
    out = tmp_path_factory.mktemp("offline") / "run.rrd"
    p = subprocess.run([sys.executable, "-m", "services.viewer", "--mcap", str(mcap), "--save", str(out),
                        "--model", str(model_path)], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(ROOT), **rerun_home))
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"drew {n} messages" in p.stdout and "0 rejected, 0 undrawable, 0 gaps" in p.stdout, p.stdout
    return out


def test_offline_mcap_to_rrd_has_every_view(offline_rrd):
    out = offline_rrd
    assert rrd.check(out, reward_terms=REWARD_TERMS) == []
    ents = rrd.entities(out)
    # The 200 Hz shelf and 250 Hz drive streams arrive whole (+1: the static series name row).
    assert ents["/plots/joint/l_elbow_pitch/shelf"].rows == 400 + 1
    assert ents["/plots/joint/l_elbow_pitch/actual"].rows == 500 + 1
    # 3D poses are decimated to --pose-hz (30) on message time: about 60 per copy over 2 s.
    assert 55 <= ents["/world/ghost/l_forearm"].rows <= 70
    assert ents["/world/twin/l_forearm"].rows == 16   # 8 Hz tf, all of them
    assert any(c.startswith("Mesh3D") for c in ents["/world/twin/trunk/geom/mesh/0"].components)
    for panel in ("twin", "gate", "sim", "actuator", "shelf", "recorder", "run", "viewer"):
        assert f"/status/{panel}" in ents, panel
    # the plan as proposed, as the twin verified it, and as the drives executed it, side by side
    for layer in ("candidate", "verified", "executed"):
        assert f"/plots/plan/{layer}/l_elbow_pitch" in ents, layer
    assert ents["/plots/plan/verified/l_elbow_pitch"].rows == 17 + 1
    assert "/plots/watch/divergence_deg" in ents
    lines = rrd.timelines(out)
    for timeline in ("wall_time", "sim_time", "episode", "plan_time", "demo_time"):
        assert lines.get(timeline, 0) > 0, lines


def test_offline_draws_the_recorded_values(offline_rrd, recording, model_path):
    """What is drawn is what was recorded: each joint's angle in degrees on its own plot at its stamp,
    the wheel, and the ghost and drive poses where MuJoCo's forward kinematics puts the bodies."""
    out, (mcap, _) = offline_rrd, recording
    shelf, feedback = recorded(mcap, topics.SHELF_JOINTS), recorded(mcap, topics.ACTUATOR_FEEDBACK)
    for source, msgs in (("shelf", shelf), ("actual", feedback)):
        for name in BHR_JOINTS:   # the synthetic run moves no two joints alike: a swap fails here
            entity = f"/plots/joint/{name}/{source}"
            want = [(stamp, math.degrees(next(j.position for j in msg.joints if j.name == name))) for stamp, msg in msgs]
            drawn = rrd.rows(out, entity, "Scalars:scalars")
            assert [t for t, _ in drawn] == [t for t, _ in want], entity
            np.testing.assert_allclose([v for _, [v] in drawn], [v for _, v in want], rtol=0, atol=1e-9,
                                       err_msg=entity)
            assert rrd.static(out, entity, "SeriesLines:names") == [[source]], entity
    # One series per twin: the mirror's and the watch's wheels, at the same moments, never in one line.
    tasks = recorded(mcap, topics.TWIN_TASK)
    for mode in ("mirror", "watch"):
        want = [(t, math.degrees(m.wheel_rad)) for t, m in tasks if m.mode == mode]
        wheel = rrd.rows(out, f"/plots/task/wheel_deg/{mode}", "Scalars:scalars")
        assert len(want) > 10 and [t for t, _ in wheel] == [t for t, _ in want], mode
        np.testing.assert_allclose([v for _, [v] in wheel], [v for _, v in want], rtol=0, atol=1e-9, err_msg=mode)
        assert rrd.static(out, f"/plots/task/wheel_deg/{mode}", "SeriesLines:names") == [[f"wheel ({mode})"]]
    target = rrd.rows(out, "/plots/task/wheel_deg/target", "Scalars:scalars")
    assert len(target) == len(tasks) and all(abs(v - 30.0) < 1e-9 for _, [v] in target)

    model = mujoco.MjModel.from_xml_path(str(model_path))
    data = mujoco.MjData(model)
    for layer, msgs in (("/world/ghost", shelf), ("/world/drives/actual", feedback)):
        by_stamp = dict(msgs)
        for body in ("l_forearm", "r_palm"):
            positions = rrd.rows(out, f"{layer}/{body}", "Transform3D:translation")
            quats = dict(rrd.rows(out, f"{layer}/{body}", "Transform3D:quaternion"))
            assert len(positions) >= 55, (layer, body)
            for stamp, [pos] in positions:
                for j in by_stamp[stamp].joints:
                    data.qpos[model.joint(j.name).qposadr[0]] = j.position
                mujoco.mj_kinematics(model, data)
                b = model.body(body).id
                np.testing.assert_allclose(pos, data.xpos[b], atol=1e-6, err_msg=f"{layer}/{body} at {stamp}")
                w, x, y, z = data.xquat[b]
                assert abs(abs(np.dot(quats[stamp][0], [x, y, z, w])) - 1) < 1e-6, f"{layer}/{body} at {stamp}"


def test_offline_plots_each_processs_clock(offline_rrd, recording):
    """tsc/clock/offset/<service> (across hosts): one offset series and one uncertainty series per process,
    in ms at each status's stamp, the reference at 0; the devices tab gets the two plots only then."""
    from services.viewer import blueprint as bp
    out, (mcap, _) = offline_rrd, recording
    for service in ("sim", "launch"):
        statuses = recorded(mcap, topics.clock_key(service))
        assert len(statuses) >= 3, service
        for entity, field in ((bp.clock_series(bp.CLOCK_OFFSET, service), "offset_ns"),
                              (bp.clock_series(bp.CLOCK_UNCERTAINTY, service), "uncertainty_ns")):
            drawn = rrd.rows(out, entity, "Scalars:scalars")
            assert [t for t, _ in drawn] == [t for t, _ in statuses], entity
            np.testing.assert_allclose([v for _, [v] in drawn], [getattr(m, field) / 1e6 for _, m in statuses],
                                       rtol=0, atol=1e-9, err_msg=entity)
            assert rrd.static(out, entity, "SeriesLines:names") == [[service]], entity
    sim = rrd.rows(out, bp.clock_series(bp.CLOCK_OFFSET, "sim"), "Scalars:scalars")
    assert all(-201 < v < -199 for _, [v] in sim), sim   # the synthetic sim runs 200 ms ahead

    def origins(container) -> list[str]:   # the layout's views, by origin
        inner = [o for c in getattr(container, "contents", None) or [] for o in origins(c)]
        return inner + ([container.origin] if hasattr(container, "origin") else [])
    assert {bp.CLOCK_OFFSET, bp.CLOCK_UNCERTAINTY} <= set(origins(bp.make_blueprint(clocks=True).root_container))
    assert bp.CLOCK_OFFSET not in origins(bp.make_blueprint().root_container)

def test_offline_reads_like_a_key(offline_rrd, recording):
    """What makes the view read at a glance, checked in what was drawn: one colour per role on every
    plot and in the key, each joint's limits beside its series, returns named by variant and seed,
    the phases on their own entity, and the plan on wall_time from the moment it played."""
    from services.viewer import blueprint as bp
    out, (mcap, _) = offline_rrd, recording
    key = rrd.static(out, "/status/key", "TextDocument:text")[0][0]
    for role, ((r, g, b), _) in bp.ROLES.items():
        assert f"`#{r:02x}{g:02x}{b:02x}` | **{role}**" in key, role
    for source in ("shelf", "twin", "command", "actual", "shelf_raw"):
        [[rgba]] = rrd.static(out, f"/plots/joint/l_elbow_pitch/{source}", "SeriesLines:colors")
        assert rgba >> 8 == int.from_bytes(bytes(bp.color(source)), "big"), source
    for joint, (lo, hi) in TABLE3_LIMITS_DEG.items():
        limits = rrd.rows(out, f"/plots/joint/{joint}/limits", "Scalars:scalars")
        assert len(limits) >= 2 and all(v == [lo, hi] for _, v in limits), joint
    assert rrd.static(out, "/plots/episode/return/a0", "SeriesLines:names") == [["tsc seed 7"]]
    phases = [text for _, [text] in rrd.rows(out, "/logs/phases", "TextLog:text")]
    assert [p.split(":")[0] for p in phases] == ["training", "verification", "playback"], phases
    # the candidate on wall_time from the moment the drives began it, point for point
    began = min(t for t, m in recorded(mcap, topics.ACTUATOR_STATUS) if m.mode == "plan")
    [(_, candidate)] = recorded(mcap, topics.PLAN_CANDIDATE)
    j = list(candidate.joint_names).index("l_elbow_pitch")
    plan = rrd.rows(out, "/plots/plan/candidate/l_elbow_pitch", "Scalars:scalars")
    assert [t for t, _ in plan] == [began + round(p.t_s * 1e9) for p in candidate.points]
    np.testing.assert_allclose([v for _, [v] in plan], [math.degrees(p.positions_rad[j]) for p in candidate.points],
                               atol=1e-9)


def test_the_screenshots_show_every_tab():
    """make screenshots' shots between them show every 3D, status and plot tab of the layout."""
    from services.viewer import blueprint as bp
    from services.viewer.screenshots import SHOTS
    three_d, status, plots = (set(s[i] for s in SHOTS.values()) for i in range(3))
    assert three_d == set(bp.THREE_D_TABS) and plots == set(bp.PLOT_TABS)
    assert status == {"key", *bp.STATUS_PANELS, "logs"}


@pytest.mark.skipif(not __import__("services.viewer.screenshots", fromlist=["x"]).vulkan_drivers(),
                    reason="no Vulkan driver for the headless native viewer (apt-get install mesa-vulkan-drivers)")
def test_screenshots_of_every_tab_from_the_native_viewer(offline_rrd, rerun_home, tmp_path):
    """The real viewer, headless on software Vulkan, driven by the SDK's viewer client: one PNG per
    shot, at the size asked, each showing another set of tabs (no two pictures alike). Three shots
    here (each tab group changes between them); make screenshots takes all ten, every tab in one."""
    import struct
    from services.viewer.screenshots import SHOTS
    shots = ["joints", "devices", "task"]
    assert len({SHOTS[s][i] for s in shots for i in range(3)}) == 9, "every tab group changes between the three"
    out = tmp_path / "img"
    p = subprocess.run([sys.executable, "-m", "services.viewer.screenshots", str(offline_rrd), "--out", str(out),
                        "--size", "1280x720", "--only", *shots], cwd=ROOT, capture_output=True, text=True,
                       timeout=180, env=dict(os.environ, PYTHONPATH=str(ROOT), **rerun_home))
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    assert sorted(x.name for x in out.iterdir()) == sorted(f"{s}.png" for s in shots)
    pictures = {}
    for stem in shots:
        data = (out / f"{stem}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", stem
        width, height = struct.unpack(">II", data[16:24])
        assert max(width, height) == 1280, (stem, width, height)
        pictures[stem] = data
    assert len(set(pictures.values())) == len(shots), "two shots came out the same: a tab did not change"


def test_offline_reads_a_crashed_recording_up_to_the_tear(start_service, model_path, tmp_path):
    torn = tmp_path / "crashed.mcap"
    # Small chunks so a tear leaves most of the file readable, as a recorder's periodic flushes do.
    n = write_mcap(torn, Run(seconds=2.0).messages(), chunk_size=16_384)
    data = torn.read_bytes()
    # Torn 60 % into the data section (the footer's summary_start: the last 8 bytes are the magic,
    # before them the footer's summary_start, summary_offset_start and crc): no summary, no footer,
    # part of a chunk at the end. Not 60 % of the file: the summary's share of it grows with the schemas.
    summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")
    torn.write_bytes(data[: int(summary_start * 0.6)])
    readable = scan(torn)
    assert not readable.complete and 0.3 * n < readable.messages < n
    out = tmp_path / "crashed.rrd"
    p = start_service("services.viewer", "--mcap", str(torn), "--save", str(out), "--model", str(model_path))
    assert wait_exit(p) == 0, p.output()
    assert "torn record" in p.output()
    assert viewer_output(p)["received"] == readable.messages
    ok, text = rrd.verify(out)
    assert ok, text
    assert "/world/twin/l_forearm" in data_entities(out)


def _blocked_reading(pid: int) -> bool:
    """The process's main thread sits in read(2): Linux's /proc/<pid>/syscall starts with its number."""
    try:
        return Path(f"/proc/{pid}/syscall").read_text().split()[0] in ("0", "63")   # read: x86-64 0, arm64 63
    except (OSError, IndexError):
        return False


def test_offline_ctrl_c_keeps_what_was_drawn_and_exits_130(start_service, model_path, tmp_path):
    """Ctrl-C in the middle of a file: a valid .rrd of every message drawn so far, exit status 130.

    The recording comes through a FIFO, so "the middle" is a fact, not a moment guessed: half the
    file is written, the viewer reads all of it and blocks for more, then it gets SIGINT."""
    import fcntl
    import termios

    whole = tmp_path / "whole.mcap"
    write_mcap(whole, Run(seconds=2.0).messages(), chunk_size=16_384)
    data = whole.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])
    expected = scan(half).messages            # the complete chunks of the first half
    fifo = tmp_path / "live.mcap"
    os.mkfifo(fifo)
    out = tmp_path / "interrupted.rrd"
    p = start_service("services.viewer", "--mcap", str(fifo), "--save", str(out), "--model", str(model_path))
    with open(fifo, "wb") as w:                 # opens once the viewer does
        w.write(data[: len(data) // 2])
        w.flush()
        unread = lambda: int.from_bytes(fcntl.ioctl(w, termios.FIONREAD, b"\0\0\0\0"), "little")  # noqa: E731
        wait_until(lambda: unread() == 0 and _blocked_reading(p.proc.pid), 60, "the viewer to wait for more")
        p.proc.send_signal(signal.SIGINT)
        assert wait_exit(p) == 130, p.output()
    assert "interrupted" in p.output()
    assert viewer_output(p)["received"] == expected
    ok, text = rrd.verify(out)
    assert ok, text
    shelf = [m for m in read_messages(half) if m.key == topics.SHELF_JOINTS]
    assert len(rrd.rows(out, "/plots/joint/l_elbow_pitch/shelf", "Scalars:scalars")) == len(shelf) > 0


# ---- live ------------------------------------------------------------------------------

# A live viewer's stop is bounded by --stop-timeout-s (4 s, make up's Ctrl-C budget, tested with the
# launcher); these tests check what it draws, so a machine busy enough to stretch that is no failure.
LIVE = ("--stop-timeout-s", "30")

def heard(bus, key: str) -> list:
    """Every message that arrives on `key` (a service's status: proof that it is up and met us)."""
    got: list = []
    bus.subscribe(key, lambda msg, meta: got.append(msg))
    return got


def publish_run(bus, run: Run, prefix: str = "", speed: float = 4.0, extra=()) -> int:
    """Publish a synthetic run on the bus, paced at `speed` x real time, keeping its stamps.

    Every key's publisher is declared and matched first: a message put before a subscriber has
    met its publisher is lost."""
    messages = list(run.messages())
    pubs = {}
    for key, _, _ in messages:
        out_key = f"{prefix}/{key}" if prefix else key
        if out_key not in pubs:
            pubs[out_key] = bus.publisher(out_key)
            wait_matched(pubs[out_key])
    t0_wall, t0_stamp, n = time.perf_counter(), None, 0
    for key, msg, stamp in messages:
        t0_stamp = stamp if t0_stamp is None else t0_stamp
        due = (stamp - t0_stamp) / 1e9 / speed
        delay = due - (time.perf_counter() - t0_wall)
        if delay > 0:
            time.sleep(delay)
        pubs[f"{prefix}/{key}" if prefix else key].put(msg, stamp_ns=stamp)
        n += 1
    for key, payload in extra:
        bus.session.put(key, payload)
    return n


def test_live_viewer_draws_the_bus_and_counts_bad_input(start_service, bus, model_path, tmp_path):
    out = tmp_path / "live.rrd"
    statuses = heard(bus, "tsc/viewer/status")
    p = start_service("services.viewer", *LIVE, "--save", str(out), "--model", str(model_path))
    wait_until(lambda: statuses, 60, "the viewer's first tsc/viewer/status")
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    nan_joint = JointStates()
    nan_joint.joints.add(name="l_elbow_pitch", position=float("nan"))
    garbage = [("tsc/twin/task", b"\xff\xff\xff\xff\xff"), ("tsc/unregistered/stream", b"\x08\x01"),
               ("tsc/shelf/joints", nan_joint.SerializeToString())]
    n = publish_run(bus, Run(seconds=2.0), extra=garbage)
    wait_until(lambda: statuses[-1].counters["rejected"] >= 2 and statuses[-1].counters["undrawable"] >= 1, 60,
               "the viewer to count the bad input")
    last = statuses[-1]
    assert last.counters["rejected"] == 2 and last.counters["undrawable"] == 1, last
    assert last.counters["received"] >= n and last.counters["dropped"] == 0, last
    assert p.proc.poll() is None, "bad input must not stop the viewer"
    assert p.stop() == 0, p.output()
    assert "rejected tsc/twin/task" in p.output()
    assert rrd.check(out, reward_terms=REWARD_TERMS) == []


# Sequence numbers a lossy stream skipped: 3 + 1 + 5 = 9 missing of 0..59.
MISSING = {10, 11, 12, 30, 45, 46, 47, 48, 49}


def test_gaps_are_counted_exactly_by_the_recorder_and_the_viewer(start_service, bus, tmp_path):
    """A stream with holes in its sequence numbers (put_bytes with skipped seqs, as a replay of a
    lossy recording puts them): the recorder's metadata, the live viewer's counters and the
    offline viewer of that recording all count the 9 missing messages, no more, no less."""
    mcap, live, offline = tmp_path / "gaps.mcap", tmp_path / "gaps-live.rrd", tmp_path / "gaps-offline.rrd"
    recorder_up, viewer_status = heard(bus, "tsc/recorder/status"), heard(bus, "tsc/viewer/status")
    recorder = start_service("services.recorder", "--out", str(mcap))
    viewer = start_service("services.viewer", *LIVE, "--save", str(live), "--model", "none")
    wait_until(lambda: recorder_up and viewer_status, 60, "the recorder's and the viewer's first status")
    pub = bus.publisher("tsc/shelf/status")
    wait_matched(pub)
    sent = [s for s in range(60) if s not in MISSING]
    for s in sent:
        pub.put_bytes(tsc.ShelfStatus(frames_good=s).SerializeToString(), seq=s)
    wait_until(lambda: viewer_status[-1].counters["gaps"] >= len(MISSING), 60, "the viewer to count the gaps")
    assert viewer_status[-1].counters["gaps"] == len(MISSING)
    # The recorder has the whole stream once its last message is in the (still open) file.
    wait_until(lambda: 59 in {m.sequence for m in read_messages(mcap) if m.key == "tsc/shelf/status"}, 60,
               "the recorder to flush the last message")
    assert viewer.stop() == 0, viewer.output()
    assert recorder.stop() == 0, recorder.output()
    assert viewer_output(viewer)["gaps"] == len(MISSING)
    assert rrd.viewer_table(live)["tsc/shelf/status"]["gaps"] == len(MISSING)
    stats = scan(mcap)
    assert stats.metadata["tsc.gaps"]["tsc/shelf/status"] == str(len(MISSING))
    p = start_service("services.viewer", "--mcap", str(mcap), "--save", str(offline), "--model", "none")
    assert wait_exit(p) == 0, p.output()
    assert viewer_output(p)["gaps"] == len(MISSING)
    assert rrd.viewer_table(offline)["tsc/shelf/status"] == {"received": len(sent), "gaps": len(MISSING),
                                                             "rejected": 0, "dropped": 0}


def test_live_viewer_behind_drops_the_oldest_and_counts_them(start_service, bus, tmp_path):
    """--max-backlog: a viewer that cannot keep up sheds queued messages, and every one is
    accounted for: drawn + dropped = sent, and a dropped message is no gap on the bus."""
    out = tmp_path / "behind.rrd"
    statuses = heard(bus, "tsc/viewer/status")
    # One message drawn per pass of the loop, at most 5 queued: a burst of 3000 is far too fast.
    p = start_service("services.viewer", *LIVE, "--save", str(out), "--model", "none", "--max-batch", "1",
                      "--max-backlog", "5", "--exit-on-summary")
    wait_until(lambda: statuses, 60, "the viewer's first tsc/viewer/status")
    flood, summary = bus.publisher("tsc/shelf/status"), bus.publisher("tsc/run/summary")
    wait_matched(flood)
    wait_matched(summary)
    n = 3000
    for i in range(n):
        flood.put(tsc.ShelfStatus(frames_good=i))
    summary.put(tsc.RunSummary(fields={"sent": str(n)}))   # the newest message is never the one shed
    assert wait_exit(p) == 0, p.output()
    row = rrd.viewer_table(out)["tsc/shelf/status"]
    assert row["dropped"] > 0, row
    assert row["received"] + row["dropped"] == n and row["gaps"] == 0, row
    counts = viewer_output(p)
    assert counts["dropped"] == sum(r["dropped"] for r in rrd.viewer_table(out).values()) and counts["gaps"] == 0
    assert "fell behind, dropped" in p.output()
    assert rrd.verify(out)[0]


def test_a_live_viewer_behind_sheds_late_periodic_samples_and_draws_every_event(start_service, bus, tmp_path):
    """--max-lag-s: a periodic sample that waited longer than that for its turn is shed unread and
    counted (the next one supersedes it), while every event is drawn however late. With a lag bound
    of 1 microsecond every sample comes too late; the episodes among them must all be drawn, and
    --keep-every-s keeps every periodic stream on screen: its first sample, one a second after, and
    the first of each twin mode (the plan check's few among the mirror's many)."""
    from services.viewer import blueprint as bp
    out = tmp_path / "late.rrd"
    statuses = heard(bus, "tsc/viewer/status")
    p = start_service("services.viewer", *LIVE, "--save", str(out), "--model", "none", "--max-lag-s", "1e-6",
                      "--exit-on-summary")
    wait_until(lambda: statuses, 60, "the viewer's first tsc/viewer/status")
    flood, episodes, task, gate, summary = (bus.publisher(k) for k in (
        "tsc/shelf/status", "tsc/learner/episode", "tsc/twin/task", "tsc/twin/gate", "tsc/run/summary"))
    for pub in (flood, episodes, task, gate, summary):
        wait_matched(pub)
    n, every = 2000, 100
    for i in range(n):
        flood.put(tsc.ShelfStatus(frames_good=i))
        if i % every == 0:
            episodes.put(tsc.LearnerEpisode(run="late", agent=0, episode=i // every, episode_return=float(i)))
        if i % 10 == 0:
            task.put(tsc.TwinTask(mode="mirror", step=i))
    for i in range(3):
        task.put(tsc.TwinTask(mode="verified", step=i))
    sparse, spacing = 6, 0.4   # a rare stream: 2 s of it, one sample drawn per second at least
    for i in range(sparse):
        gate.put(tsc.MirrorGate(open=True, rejected=i))
        time.sleep(spacing)
    summary.put(tsc.RunSummary(fields={"sent": str(n)}))
    assert wait_exit(p) == 0, p.output()
    rows = rrd.viewer_table(out)
    assert rows["tsc/learner/episode"] == {"received": n // every, "gaps": 0, "rejected": 0, "dropped": 0}, rows
    assert rows["tsc/run/summary"]["received"] == 1, rows
    shed = rows["tsc/shelf/status"]
    assert shed["dropped"] > 0 and shed["received"] + shed["dropped"] == n and shed["gaps"] == 0, rows
    assert shed["received"] >= 1, rows
    twin = rows["tsc/twin/task"]
    assert twin["received"] >= 2 and twin["dropped"] > 0 and twin["received"] + twin["dropped"] == n // 10 + 3, rows
    rare = rows["tsc/twin/gate"]
    assert rare["received"] >= 2 and rare["dropped"] >= 1 and rare["received"] + rare["dropped"] == sparse, rows
    drawn = set(rrd.entities(out))
    assert {bp.task_series(bp.WHEEL, "mirror"), bp.task_series(bp.WHEEL, "verified")} <= drawn, sorted(drawn)
    # Its own status, periodic too, may be shed as well: the total is every row's.
    assert viewer_output(p)["dropped"] == sum(r["dropped"] for r in rows.values())
    assert "fell behind, dropped" in p.output()
    assert rrd.verify(out)[0]


def test_replayed_run_gives_the_same_entities_as_offline(start_service, recording, offline_rrd, model_path, tmp_path):
    """A recording put back on the bus by services.replay under a prefix draws what the file draws."""
    mcap, _ = recording
    live = tmp_path / "replayed.rrd"
    q = start_service("services.viewer", *LIVE, "--prefix", "replay", "--save", str(live), "--model", str(model_path),
                      "--exit-on-summary")
    q.wait_for_output("viewer: listening on replay/tsc/**", timeout=30)
    # --delay: the replay waits (at most 30 s) for the viewer to match every key before playing.
    replay = start_service("services.replay", str(mcap), "--prefix", "replay", "--rate", "2", "--delay", "30")
    assert wait_exit(replay) == 0, replay.output()
    assert wait_exit(q) == 0, q.output()   # --exit-on-summary: the run's last message ends it
    assert "0 rejected" in q.output()
    assert data_entities(live) == data_entities(offline_rrd)


def test_live_and_recorded_run_give_the_same_entities(start_service, bus, model_path, tmp_path):
    """The live viewer and the viewer on the recorder's MCAP of that same run draw the same things."""
    mcap, live, offline = tmp_path / "rec.mcap", tmp_path / "live.rrd", tmp_path / "from-mcap.rrd"
    recorder_up, viewer_up = heard(bus, "tsc/recorder/status"), heard(bus, "tsc/viewer/status")
    recorder = start_service("services.recorder", "--out", str(mcap))
    viewer = start_service("services.viewer", *LIVE, "--save", str(live), "--model", str(model_path), "--exit-on-summary")
    wait_until(lambda: recorder_up and viewer_up, 60, "the recorder's and the viewer's first status")
    publish_run(bus, Run(seconds=2.0))
    # The run ends with tsc/run/summary: the viewer stops once it has drawn it, the recorder is
    # stopped once it is in the file.
    assert wait_exit(viewer) == 0, viewer.output()
    wait_until(lambda: any(m.key == "tsc/run/summary" for m in read_messages(mcap)), 60,
               "the recorder to flush the run's last message")
    assert recorder.stop() == 0, recorder.output()
    p = start_service("services.viewer", "--mcap", str(mcap), "--save", str(offline), "--model", str(model_path))
    assert wait_exit(p) == 0, p.output()
    assert "0 rejected" in p.output()
    assert rrd.check(offline, reward_terms=REWARD_TERMS) == []
    assert data_entities(live) == data_entities(offline)


def test_serve_gives_a_web_viewer_on_localhost(start_service, tmp_path):
    import socket
    import urllib.request

    from services.bus import free_port
    web, grpc = free_port(), free_port()
    p = start_service("services.viewer", *LIVE, "--serve", "--web-port", str(web), "--grpc-port", str(grpc), "--model", "none")
    p.wait_for_output("viewer: listening", timeout=30)
    assert f"http://localhost:{web}" in p.output()
    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
        assert r.status == 200 and b"<html" in r.read().lower()
    with socket.create_connection(("127.0.0.1", grpc), timeout=5):
        pass  # the gRPC server the web viewer reads from
    assert p.stop() == 0, p.output()


# A schema that breaks protoc's JSON-name rule makes Rerun's importer refuse the whole recording:
# tests/test_foundation.py::test_no_field_names_clash_in_camel_case names the field when this fails.
def test_plain_rerun_imports_a_recording_in_our_layout(recording, tmp_path):
    """`rerun FILE.mcap` (no viewer of ours) shows the twin's transforms from the recorder's layout."""
    mcap, _ = recording
    out = tmp_path / "plain.rrd"
    p = subprocess.run([RERUN, "mcap", "convert", str(mcap), "-o", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "Failed to load MCAP" not in p.stderr, p.stderr[-2000:]
    ents = rrd.entities(out)
    assert any(c.startswith("Transform3D:") for c in ents["/tsc/twin/tf"].components), ents.get("/tsc/twin/tf")
    assert "/tsc/twin/scene" in ents
