"""The Rerun viewer: offline from MCAP, live from the bus, replayed under a prefix, bad input.

Every test runs the viewer as a real process and checks its .rrd with the real `rerun` CLI
(`rrd verify`, `rrd print`) through services.viewer.inspect.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from schemas.gen import tsc_pb2 as tsc
from services.viewer import inspect as rrd
from services.viewer.geometry import Kinematics, from_mujoco, from_scene_update, load_models
from services.viewer.recording import Rejected, decode
from services.viewer.synthetic import MJCF, Run, scene_update, write_mcap, write_model

REWARD_TERMS = ("r_o", "r_d", "r_p", "r1", "r2", "r3")
RERUN = str(Path(sys.executable).with_name("rerun"))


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


def wait_exit(proc, timeout=60.0) -> int:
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
    kins = load_models("auto", Path(__file__).resolve().parent.parent / "twin")
    if not kins:
        pytest.skip("twin/ has no model yet")
    bhr = next((k for k in kins if k.knows(["l_shoulder_pitch"])), None)
    assert bhr is not None, [k.path for k in kins]
    moved = bhr.poses(["l_elbow_pitch"], [0.5])
    still = bhr.poses(["l_elbow_pitch"], [0.0])
    # The elbow turns the forearm about its own origin: its orientation changes, the upper arm's does not.
    assert not np.allclose(moved["l_forearm"][1], still["l_forearm"][1])
    np.testing.assert_allclose(moved["l_upper_arm"][1], still["l_upper_arm"][1])
    planar = next((k for k in kins if k.knows(["theta_o"])), None)   # exp1's arm, for its ghost
    if planar is not None:
        assert planar.arm_bodies() >= {"upper_arm", "forearm", "hand"}


def test_offline_with_the_sims_own_scene_and_the_real_twin(start_service, tmp_path):
    """The sim's twin/foxglove.py messages of the real BHR model, drawn with the ghost from twin.bhr."""
    bhr = pytest.importorskip("twin.bhr")
    pytest.importorskip("twin.foxglove")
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
        assert t.key in handlers or t.msg is tsc.ServiceStatus, f"{t.key}: no drawing in services/viewer/recording.py"
        assert t.key in synthesised or t.key == "tsc/viewer/status", f"{t.key}: not in services/viewer/synthetic.py"


def test_each_copy_is_posed_by_the_model_that_knows_its_joints():
    """exp1's planar arm and exp2's BHR arms: the ghost picks its model from the joint names it gets."""
    import rerun as rr
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from services.bus import Meta
    from services.viewer.recording import TwinRecording
    kins = load_models("auto", Path(__file__).resolve().parent.parent / "twin")
    if len(kins) < 2:
        pytest.skip("twin/ lacks the BHR or the planar model")
    rr.init("test_viewer_models", spawn=False)
    rr.memory_recording()
    rec = TwinRecording(kins)
    for names, model in ((["theta_o", "theta_a", "theta_b"], "twin.planar"), (["l_elbow_pitch"], "twin.bhr")):
        msg = JointStates()
        for n in names:
            msg.joints.add(name=n, position=0.1)
        assert rec.ingest("tsc/shelf/joints", msg.SerializeToString(), Meta("tsc/shelf/joints", -1, 1, 1))
        rec.flush()
        assert rec._layers["ghost"].kin.path == model
    task = tsc.TwinTask(fingertip_x=0.1, fingertip_y=0.2, target_x=0.1, target_y=0.21, track_point=2)
    assert rec.ingest("tsc/twin/task", task.SerializeToString(), Meta("tsc/twin/task", -1, 2, 2))
    assert rec.counters()["undrawable"] == 0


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
                 "--nice", "--stop-timeout-s", "--max-backlog"):
        assert flag in out, flag


# ---- offline ---------------------------------------------------------------------------

def test_offline_mcap_to_rrd_has_every_view(start_service, recording, model_path, tmp_path):
    mcap, n = recording
    out = tmp_path / "run.rrd"
    p = start_service("services.viewer", "--mcap", str(mcap), "--save", str(out), "--model", str(model_path))
    assert wait_exit(p) == 0, p.output()
    assert f"drew {n} messages" in p.output() and "0 rejected" in p.output()
    assert rrd.check(out, reward_terms=REWARD_TERMS) == []
    ents = rrd.entities(out)
    # The 200 Hz shelf and 250 Hz drive streams arrive whole (+1: the static series name row).
    assert ents["/plots/joint/l_elbow_pitch/shelf"].rows == 400 + 1
    assert ents["/plots/joint/l_elbow_pitch/actual"].rows == 500 + 1
    # 3D poses are decimated to --pose-hz (30) on message time: about 60 per copy over 2 s.
    assert 55 <= ents["/world/ghost/l_forearm"].rows <= 70
    assert ents["/world/twin/l_forearm"].rows == 16   # 8 Hz tf, all of them
    assert any(c.startswith("Mesh3D") for c in ents["/world/twin/trunk/geom/mesh/0"].components)
    for panel in ("twin", "sim", "actuator", "shelf", "recorder", "run", "viewer"):
        assert f"/status/{panel}" in ents, panel
    lines = rrd.timelines(out)
    for timeline in ("wall_time", "sim_time", "episode", "plan_time", "demo_time"):
        assert lines.get(timeline, 0) > 0, lines


def test_offline_reads_a_crashed_recording_up_to_the_tear(start_service, recording, model_path, tmp_path):
    mcap, n = recording
    torn = tmp_path / "crashed.mcap"
    # Small chunks so a tear leaves most of the file readable, as a recorder's periodic flushes do.
    from mcap_protobuf.writer import Writer
    with open(torn, "wb") as f:
        w = Writer(f, chunk_size=16_384)
        for i, (key, msg, stamp) in enumerate(Run(seconds=2.0).messages()):
            w.write_message(key, msg, log_time=stamp, publish_time=stamp, sequence=i)
        w.finish()
    data = torn.read_bytes()
    torn.write_bytes(data[: int(len(data) * 0.6)])  # no summary, no footer, half a chunk at the end
    out = tmp_path / "crashed.rrd"
    p = start_service("services.viewer", "--mcap", str(torn), "--save", str(out), "--model", str(model_path))
    assert wait_exit(p) == 0, p.output()
    assert "torn record" in p.output()
    drew = int(p.output().split("viewer: drew ")[1].split(" ")[0])
    assert 0.3 * n < drew < n
    ok, text = rrd.verify(out)
    assert ok, text
    assert "/world/twin/l_forearm" in data_entities(out)


# ---- live ------------------------------------------------------------------------------

def publish_run(bus, run: Run, prefix: str = "", speed: float = 4.0, extra=()) -> int:
    """Publish a synthetic run on the bus, paced at `speed` x real time, keeping its stamps."""
    pubs = {}
    t0_wall, t0_stamp, n = time.perf_counter(), None, 0
    for key, msg, stamp in run.messages():
        t0_stamp = stamp if t0_stamp is None else t0_stamp
        due = (stamp - t0_stamp) / 1e9 / speed
        delay = due - (time.perf_counter() - t0_wall)
        if delay > 0:
            time.sleep(delay)
        out_key = f"{prefix}/{key}" if prefix else key
        if out_key not in pubs:
            pubs[out_key] = bus.publisher(out_key)
        pubs[out_key].put(msg, stamp_ns=stamp)
        n += 1
    for key, payload in extra:
        bus.session.put(key, payload)
    return n


def test_live_viewer_draws_the_bus_and_counts_bad_input(start_service, bus, model_path, tmp_path):
    out = tmp_path / "live.rrd"
    statuses = []
    bus.subscribe("tsc/viewer/status", lambda msg, meta: statuses.append(msg))
    p = start_service("services.viewer", "--save", str(out), "--model", str(model_path))
    p.wait_for_output("viewer: listening on tsc/**", timeout=30)
    time.sleep(0.5)  # let the peers mesh before the take starts
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    nan_joint = JointStates()
    nan_joint.joints.add(name="l_elbow_pitch", position=float("nan"))
    garbage = [("tsc/twin/task", b"\xff\xff\xff\xff\xff"), ("tsc/unregistered/stream", b"\x08\x01"),
               ("tsc/shelf/joints", nan_joint.SerializeToString())]
    publish_run(bus, Run(seconds=2.0), extra=garbage)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not (statuses and statuses[-1].counters["rejected"] >= 2
                                               and statuses[-1].counters["undrawable"] >= 1):
        time.sleep(0.1)
    assert statuses, "the viewer published no tsc/viewer/status"
    last = statuses[-1]
    assert last.counters["rejected"] == 2 and last.counters["undrawable"] == 1, last
    assert last.counters["received"] > 2000 and last.counters["dropped"] == 0, last
    assert p.proc.poll() is None, "bad input must not stop the viewer"
    assert p.stop() == 0, p.output()
    assert "rejected tsc/twin/task" in p.output()
    assert rrd.check(out, reward_terms=REWARD_TERMS) == []


def test_replayed_run_gives_the_same_entities_as_offline(start_service, recording, model_path, tmp_path):
    """A recording put back on the bus by services.replay under a prefix draws what the file draws."""
    mcap, _ = recording
    offline = tmp_path / "offline.rrd"
    p = start_service("services.viewer", "--mcap", str(mcap), "--save", str(offline), "--model", str(model_path))
    assert wait_exit(p) == 0, p.output()
    live = tmp_path / "replayed.rrd"
    q = start_service("services.viewer", "--prefix", "replay", "--save", str(live), "--model", str(model_path),
                      "--exit-on-summary")
    q.wait_for_output("viewer: listening on replay/tsc/**", timeout=30)
    replay = start_service("services.replay", str(mcap), "--prefix", "replay", "--rate", "2")
    assert wait_exit(replay, 60) == 0, replay.output()
    assert wait_exit(q, 30) == 0, q.output()   # --exit-on-summary: the run's last message ends it
    assert "0 rejected" in q.output()
    assert data_entities(live) == data_entities(offline)


def test_live_and_recorded_run_give_the_same_entities(start_service, bus, model_path, tmp_path):
    """The live viewer and the viewer on the recorder's MCAP of that same run draw the same things."""
    mcap, live, offline = tmp_path / "rec.mcap", tmp_path / "live.rrd", tmp_path / "from-mcap.rrd"
    recorder = start_service("services.recorder", "--out", str(mcap))
    viewer = start_service("services.viewer", "--save", str(live), "--model", str(model_path))
    recorder.wait_for_output("recorder: recording", timeout=30)
    viewer.wait_for_output("viewer: listening", timeout=30)
    time.sleep(0.5)
    publish_run(bus, Run(seconds=2.0))
    time.sleep(1.5)  # the recorder flushes every 0.5 s; the viewer every 0.1 s
    assert viewer.stop() == 0, viewer.output()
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
    p = start_service("services.viewer", "--serve", "--web-port", str(web), "--grpc-port", str(grpc), "--model", "none")
    p.wait_for_output("viewer: listening", timeout=30)
    assert f"http://localhost:{web}" in p.output()
    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
        assert r.status == 200 and b"<html" in r.read().lower()
    with socket.create_connection(("127.0.0.1", grpc), timeout=5):
        pass  # the gRPC server the web viewer reads from
    assert p.stop() == 0, p.output()


def _camel_conflicts() -> list[str]:
    """Fields whose JSON camel-case names collide (protoc's rule); Rerun's MCAP importer refuses them."""
    out = []
    for name, d in tsc.DESCRIPTOR.message_types_by_name.items():
        seen: dict[str, str] = {}
        for f in d.fields:
            k = f.name.replace("_", "").lower()
            if k in seen:
                out.append(f"tsc.{name}: {seen[k]} / {f.name}")
            seen[k] = f.name
    return out


@pytest.mark.xfail(bool(_camel_conflicts()), strict=False,
                   reason=f"schemas/proto/tsc.proto has camel-case name conflicts {_camel_conflicts()}: "
                          "Rerun's MCAP importer then refuses the whole recording")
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
