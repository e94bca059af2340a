"""The live Foxglove bridge (services/foxglove) as a real process, against a real Foxglove WebSocket client.

The client speaks the Foxglove WebSocket protocol (subprotocol foxglove.sdk.v1, what foxglove-sdk's
server accepts) with the `websockets` package: it reads serverInfo and advertise, subscribes, reads
the binary messageData frames (opcode 0x01, subscription id u32 LE, log time u64 LE, payload) and
decodes each payload with classes built from the schema the server ADVERTISED (its base64
FileDescriptorSet), never with the registry's own classes. Messages come from a Bus publisher; the
bad input (a payload that is no protobuf, a key the registry does not know) from a raw zenoh put.
"""
from __future__ import annotations

import base64
import json
import re
import struct
import subprocess
import sys
import threading

import pytest
import zenoh
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from conftest import ROOT, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import security
from services.bus import Bus, free_port, make_config, pack_attachment
from twin.recording import schema_data

websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("foxglove", reason="the optional extra: pip install -e '.[foxglove]'")

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01
HEAD = struct.Struct("<BIQ")   # opcode, subscription id, log time (ns)
GARBAGE = b"\xff\xff\xff\xff"  # a truncated varint tag: no protobuf type decodes it
LOG_KEY = topics.log_key("probe")
STAMP0 = 1_700_000_000_123_456_789   # publishers' stamps: far from now, so a receive time can't pass for one


def message_class(schema_name: str, schema_b64: str):
    """The message class of an advertised schema: a FileDescriptorSet in a pool of its own."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool, pending = descriptor_pool.DescriptorPool(), list(fds.file)
    while pending:   # a file after the files it imports
        ready = [f for f in pending if all(d not in {p.name for p in pending} for d in f.dependency)]
        assert ready, f"{schema_name}: the advertised FileDescriptorSet lacks an import"
        for f in ready:
            pool.Add(f)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class FoxgloveClient:
    """A Foxglove WebSocket client (`with FoxgloveClient(url) as client:`): what it was told (serverInfo,
    advertised channels) and every message it got, decoded with the advertised schema, as (topic, log
    time, message)."""

    def __init__(self, url: str):
        self._connect = websockets_sync.connect(url, subprotocols=[SUBPROTOCOL], proxy=None, max_size=None,
                                                open_timeout=10)
        self.lock = threading.Lock()
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}       # advertised channel id -> its advertisement
        self.classes: dict[int, type] = {}
        self.subscriptions: dict[int, int] = {}   # our subscription id -> channel id
        self.messages: list[tuple[str, int, object]] = []
        self.errors: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)

    def __enter__(self) -> "FoxgloveClient":
        self.ws = self._connect.__enter__()
        self.reader.start()
        return self

    def __exit__(self, *exc) -> None:
        self._connect.__exit__(*exc)
        self.reader.join(5)

    def _read(self) -> None:
        try:
            for frame in self.ws:
                with self.lock:
                    self._take(frame)
        except Exception as e:   # the connection closed under us: the test's waits say what was missing
            self.errors.append(f"{type(e).__name__}: {e}")

    def _take(self, frame) -> None:
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "serverInfo":
                self.server_info = op
            elif op["op"] == "advertise":
                for ch in op["channels"]:
                    self.channels[ch["id"]] = ch
                    self.classes[ch["id"]] = message_class(ch["schemaName"], ch["schema"])
            return
        opcode, sub_id, log_time = HEAD.unpack_from(frame)
        if opcode != MESSAGE_DATA:
            return
        channel = self.subscriptions[sub_id]
        msg = self.classes[channel].FromString(bytes(frame[HEAD.size:]))
        self.messages.append((self.channels[channel]["topic"], log_time, msg))

    def advertised(self, topic: str) -> dict | None:
        with self.lock:
            return next((ch for ch in self.channels.values() if ch["topic"] == topic), None)

    def subscribe(self, *topic_names: str) -> None:
        subs = []
        with self.lock:
            for name in topic_names:
                ch = next(ch for ch in self.channels.values() if ch["topic"] == name)
                sub_id = len(self.subscriptions) + 1
                self.subscriptions[sub_id] = ch["id"]
                subs.append({"id": sub_id, "channelId": ch["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def got(self, topic: str) -> list[tuple[int, object]]:
        with self.lock:
            return [(t, m) for k, t, m in self.messages if k == topic]


def bridge(start_service, ws_port: int, *args: str):
    proc = start_service("services.foxglove", "--ws-port", str(ws_port), "--status-period", "0.2", *args)
    proc.wait_for_output(f"foxglove: serving the bus on ws://127.0.0.1:{ws_port}", timeout=30)
    return proc


def raw_put(session: zenoh.Session, key: str, payload: bytes) -> None:
    """A plain zenoh put with the bus's attachment, once a subscriber (the bridge) has met it."""
    pub = session.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    wait_until(lambda: pub.matching_status.matching, 20, f"a subscriber for {key}")
    pub.put(payload, attachment=pack_attachment(0, STAMP0))
    pub.undeclare()


def task(k: int) -> tsc.TwinTask:
    return tsc.TwinTask(task="steer_left_30", mode="mirror", step=k, wheel_rad=0.25 * k, wheel_target_rad=0.52,
                        joints_rad=[0.1 * k, -0.2], reward_terms={"r1": -0.5, "r_p": 0.125 * k})


def joint_states(k: int) -> JointStates:
    m = JointStates()
    m.timestamp.FromNanoseconds(STAMP0 + k)
    m.joints.add(name="l_elbow_pitch", position=0.5 * k, velocity=-1.5)
    m.joints.add(name="r_elbow_pitch", position=-0.25, velocity=0.0)
    return m


def log_line(k: int) -> Log:
    return Log(level=Log.WARNING, message=f"probe line {k}", name="probe", file="probe.py", line=k)


def test_the_app_decodes_what_the_bridge_advertises_and_bad_input_is_counted(start_service, bus, zenoh_port):
    ws_port = free_port()
    proc = bridge(start_service, ws_port)
    statuses: list[tsc.ServiceStatus] = []
    bus.subscribe(topics.FOXGLOVE_STATUS, lambda m, meta: statuses.append(m))
    wait_until(lambda: statuses, 20, "the bridge's first status")
    with FoxgloveClient(f"ws://127.0.0.1:{ws_port}") as client:
        wait_until(lambda: client.server_info, 10, "serverInfo")
        assert client.server_info["op"] == "serverInfo" and client.server_info["name"] == "tsc-twin"

        streams = {topics.TWIN_TASK: (tsc.TwinTask, task), topics.TWIN_JOINTS: (JointStates, joint_states),
                   LOG_KEY: (Log, log_line)}
        pubs = {key: bus.publisher(key) for key in streams}
        for key, pub in pubs.items():   # message 0: the bridge advertises each key on its first message
            assert pub.wait_matched(20), key
            pub.put(streams[key][1](0), stamp_ns=STAMP0)
        for key, (msg_type, _) in streams.items():
            ch = wait_until(lambda: client.advertised(key), 20, f"the advertisement of {key}")
            assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == \
                   ("protobuf", msg_type.DESCRIPTOR.full_name, "protobuf"), ch
            assert base64.b64decode(ch["schema"]) == schema_data(msg_type), key   # the recorder's MCAP schema
        client.subscribe(*streams)
        wait_until(lambda: statuses[-1].counters["subscriptions"] == 3, 20, "the bridge to see 3 subscriptions")
        assert statuses[-1].counters["clients"] == 1

        sent: dict[str, list[int]] = {key: [] for key in streams}
        for k in range(1, 4):
            for key, pub in pubs.items():
                stamp = STAMP0 + 1000 * k + len(sent[key])
                pub.put(streams[key][1](k), stamp_ns=stamp)
                sent[key].append(stamp)
        for key in streams:
            wait_until(lambda: len(client.got(key)) >= 3, 20, f"3 messages on {key} through the WebSocket")
        for key, (msg_type, _) in streams.items():
            got = client.got(key)
            assert [t for t, _ in got] == sent[key], key   # log time = the publisher's stamp, in order
            assert all(type(m) is not msg_type and type(m).DESCRIPTOR.full_name == msg_type.DESCRIPTOR.full_name
                       for _, m in got), "decoded with the registry's classes, not the advertised schema"
        tasks = [m for _, m in client.got(topics.TWIN_TASK)]
        for k, m in enumerate(tasks, 1):
            assert (m.task, m.mode, m.step, m.wheel_rad, m.wheel_target_rad) == ("steer_left_30", "mirror", k,
                                                                                 0.25 * k, 0.52)
            assert list(m.joints_rad) == [0.1 * k, -0.2] and dict(m.reward_terms) == {"r1": -0.5, "r_p": 0.125 * k}
        for k, (_, m) in enumerate(client.got(topics.TWIN_JOINTS), 1):
            assert m.timestamp.ToNanoseconds() == STAMP0 + k
            assert [(j.name, j.position, j.velocity) for j in m.joints] == [("l_elbow_pitch", 0.5 * k, -1.5),
                                                                             ("r_elbow_pitch", -0.25, 0.0)]
        for k, (_, m) in enumerate(client.got(LOG_KEY), 1):
            assert (m.level, m.message, m.name, m.file, m.line) == (Log.WARNING, f"probe line {k}", "probe",
                                                                     "probe.py", k)

        # Bad input: a payload that is no TwinTask on its registered key, and a key the registry does not know.
        stray = topics.ROOT + "/nobody/knows"
        raw = zenoh.open(make_config(port=zenoh_port))
        try:
            raw_put(raw, topics.TWIN_TASK, GARBAGE)
            raw_put(raw, stray, task(9).SerializeToString())
        finally:
            raw.close()
        wait_until(lambda: statuses[-1].counters.get(f"rejected:{topics.TWIN_TASK}") == 1
                   and statuses[-1].counters.get(f"unregistered:{stray}") == 1, 20, "the bridge to count the bad input")
        # ...and it goes on: the next good message comes through, the bad ones never did.
        pubs[topics.TWIN_TASK].put(task(4), stamp_ns=STAMP0 + 5000)
        wait_until(lambda: len(client.got(topics.TWIN_TASK)) == 4, 20, "a good message after the bad ones")
        assert [t for t, _ in client.got(topics.TWIN_TASK)] == sent[topics.TWIN_TASK] + [STAMP0 + 5000]
        assert client.advertised(stray) is None and proc.proc.poll() is None
        last = statuses[-1].counters
        assert (last["rejected"], last["unregistered"], last[f"rejected:{topics.TWIN_TASK}"]) == (1, 1, 1), last
        assert last["forwarded"] >= 13 and last["channels"] >= 3, last   # + the bridge's own status and log
        out = proc.output()
        assert out.count(f"not forwarding a payload of 4 bytes on {topics.TWIN_TASK}: not a tsc.TwinTask") == 1, out
        assert out.count(f"not forwarding {stray}: the key is not in the topic registry") == 1, out
        assert not client.errors, client.errors
    wait_until(lambda: statuses[-1].counters["clients"] == 0 and statuses[-1].counters["subscriptions"] == 0, 20,
               "the bridge to see the client go")
    assert proc.stop(sig=15) == 0, proc.output()[-3000:]
    summary = re.search(r"foxglove: forwarded (\d+) messages on (\d+) channels to ws://127\.0\.0\.1:\d+; "
                        r"rejected 1, unregistered 1", proc.output())
    assert summary, proc.output()[-3000:]
    assert f"  {topics.TWIN_TASK}: 1 rejected (payload not a tsc.TwinTask)" in proc.output()


def test_the_bridge_joins_a_tls_bus_as_its_own_identity(start_service, zenoh_port, tmp_path):
    """An optional service still has an identity: a certificate from `make certs`, and the rules let it
    put its status (and its log) on a bus with access control."""
    assert "foxglove" in security.identities() and "foxglove" not in topics.services_named()
    site = tmp_path / "certs"
    security.make_certs(site, ["foxglove", "recorder"])
    bridge(start_service, free_port(), "--tls", str(site))
    with Bus.open("recorder", make_config(port=zenoh_port, tls_dir=site, identity="recorder")) as listener:
        statuses: list = []
        listener.subscribe(topics.FOXGLOVE_STATUS, lambda m, meta: statuses.append(m))
        wait_until(lambda: statuses, 30, "the bridge's status, through TLS and the rules")
    assert statuses[-1].service == "foxglove" and statuses[-1].state == "serving"


def test_make_up_starts_the_bridge_only_when_asked(monkeypatch, tmp_path):
    from services.launch import deploy
    from services.launch.__main__ import build_parser, registry_disagreements, service_set

    def bridge_args(*argv: str, env: str = ""):
        monkeypatch.setenv("FOXGLOVE", env)
        args = build_parser().parse_args(list(argv))
        procs = service_set(args.mode, args, "s")
        if args.mode == "up":   # with the bridge or without, the set agrees with the registry
            assert registry_disagreements(procs) == []
        return next((p.args for p in procs if p.service == "foxglove"), None)

    assert bridge_args("up") is None and bridge_args("up", env="0") is None
    assert bridge_args("up", env="1") == [] and bridge_args("mirror", "--foxglove") == []
    assert bridge_args("up", env="9001") == ["--ws-port", "9001"] == bridge_args("up", "--foxglove", "9001")
    assert bridge_args("record", env="1") is None
    with pytest.raises(SystemExit):
        build_parser().parse_args(["up", "--foxglove", "ws"])
    # A deployment may run it on one host and need not run it at all.
    hosts = {"a": {"address": "10.0.0.1", "services": [*topics.services_named()]},
             "b": {"address": "10.0.0.2", "services": []}}
    spec = tmp_path / "d.json5"
    for b_runs in ([], ["foxglove"]):
        hosts["b"]["services"] = b_runs
        spec.write_text(json.dumps({"hosts": hosts}))
        assert deploy.load(spec).hosts["b"].services == tuple(b_runs)
    hosts["a"]["services"].append("foxglove")
    spec.write_text(json.dumps({"hosts": hosts}))
    with pytest.raises(deploy.DeploymentError, match="'foxglove' is on both"):
        deploy.load(spec)


def test_help():
    out = subprocess.run([sys.executable, "-m", "services.foxglove", "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Open connection -> Foxglove WebSocket -> ws://localhost:8765" in out.stdout
    assert "--ws-port" in out.stdout and "--keys" in out.stdout and "--zenoh-port" in out.stdout


def test_every_registered_stream_is_advertised_and_decodes_as_sent(start_service, bus):
    """One message of every stream of the registry (bench/synthetic.py's run has each, families with a
    concrete key): each key advertised with its type's schema, and a message of each decoded with the
    advertised class reads back byte for byte as it was sent."""
    from bench.synthetic import Run
    ws_port = free_port()
    bridge(start_service, ws_port)
    first: dict[str, object] = {}
    for key, msg, _ in Run(seconds=1.0).messages():
        first.setdefault(key, msg)
    # the one stream the synthetic run leaves out (a viewer draws its own heartbeat, not a recorded one)
    first[topics.VIEWER_STATUS] = tsc.ServiceStatus(service="viewer", state="running", counters={"received": 7})
    for t in topics.TOPICS:   # the run covers the registry: every stream, every family
        assert any(topics.topic(k) is t for k in first), f"the synthetic run has no {t.key}"
    with FoxgloveClient(f"ws://127.0.0.1:{ws_port}") as client:
        wait_until(lambda: client.server_info, 10, "serverInfo")
        pubs = {key: bus.publisher(key) for key in first}
        for key, pub in pubs.items():
            assert pub.wait_matched(20), key
            pub.put(first[key], stamp_ns=STAMP0)
        for key, msg in first.items():
            ch = wait_until(lambda: client.advertised(key), 20, f"the advertisement of {key}")
            assert ch["schemaName"] == type(msg).DESCRIPTOR.full_name, (key, ch["schemaName"])
        client.subscribe(*first)
        sent = {key: msg.SerializeToString(deterministic=True) for key, msg in first.items()}
        # on its own status key the bridge's heartbeats come through too: ours is one of them
        arrived = lambda key: [m for _, m in client.got(key) if m.SerializeToString(deterministic=True) == sent[key]]
        missing = set(first)

        def all_through() -> bool:
            """The protocol acknowledges no subscribe, and a server drops what a channel carries before
            it acts on one: a loaded fresh-clone run lost tsc/audit/status that way. Put what has not
            come through again, every call, until it does."""
            missing.difference_update([key for key in missing if arrived(key)])
            if not missing:
                return True
            with client.lock:
                subscribed = set(client.subscriptions.values())
            readvertised = [key for key in missing if client.advertised(key)["id"] not in subscribed]
            if readvertised:   # a channel advertised anew has a new id: a client subscribes again
                client.subscribe(*readvertised)
            for key in sorted(missing):
                pubs[key].put(first[key], stamp_ns=STAMP0 + 1)
            return False

        try:
            wait_until(all_through, 30, "every message through the WebSocket, decoded", interval=0.5)
        except AssertionError as e:
            raise AssertionError(f"{e}; never came through: {sorted(missing)}") from None
        for key, msg in first.items():
            assert type(arrived(key)[0]) is not type(msg), "decoded with the advertised schema, not the registry's class"
