"""Identity and authorization on the bus (services/security.py): real TLS sessions on loopback.

The rules are generated from the registry; each test puts through real Zenoh sessions and checks
what arrives, so a rule that let too much (or too little) through fails here.
"""
from __future__ import annotations

import datetime
import json
import os
import re
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from conftest import ROOT, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import security
from services.bus import Bus, free_port, make_config
from twin.recording import read_messages


def open_as(pki_dir: Path, name: str, port: int) -> Bus:
    return Bus.open(name, make_config(port=port, tls_dir=pki_dir, identity=name))


def raw_session(connect: list[str], tls: dict | None = None, listen: list[str] | None = None) -> zenoh.Session:
    """A session of the test's own, as an intruder opens one (bench/intruder.py): none of services/bus.py's
    config and none of the access control, only the endpoints and the TLS section given."""
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("listen/endpoints", json.dumps(listen or []))   # an intruder opens no door of its own
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(c)


def peers_within(s: zenoh.Session, seconds: float) -> list:
    """The peers `s` has met once it meets one, or when `seconds` have passed (an empty list). zenoh
    retries a refused connect about once a second, so a few seconds are several tries at the door."""
    deadline = time.monotonic() + seconds
    while not (peers := list(s.info.peers_zid())) and time.monotonic() < deadline:
        time.sleep(0.05)
    return peers


def tls_refusals(log: str) -> list[str]:
    """zenoh's lines for the TLS handshakes a service refused (services/bus.py ZENOH_LOG turns them on)."""
    return [line for line in log.splitlines() if " WARN " in line and "zenoh_link_tls::unicast: " in line]


def expired_identity(site: Path, out: Path, *names: str) -> tuple[datetime.datetime, datetime.datetime]:
    """`out` with the site's CA certificate and, per name, a key and a certificate the site's CA signed
    as security.make_certs does, but valid only from 30 days ago to yesterday. Returns those two dates."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir()
    (out / "ca.pem").write_bytes((site / "ca.pem").read_bytes())
    ca = x509.load_pem_x509_certificate((site / "ca.pem").read_bytes())
    ca_key = serialization.load_pem_private_key((site / "ca.key").read_bytes(), None)
    now = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    before, after = now - datetime.timedelta(days=30), now - datetime.timedelta(days=1)
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(before).not_valid_after(after)
                .add_extension(x509.SubjectAlternativeName([x509.DNSName(name), x509.DNSName("localhost")]),
                               critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        (out / f"{name}.key").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                            serialization.PrivateFormat.PKCS8,
                                                            serialization.NoEncryption()))
        (out / f"{name}.key").chmod(0o600)
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return before, after


def recorder_refused(pki: Path, tmp_path: Path, tls_dir: Path, *extra: str) -> str:
    """The recorder as a real process with `--tls tls_dir`, which must end with exit 2 and no traceback
    before it opens a session: a site session holding its meeting port meets no peer while it runs
    (and meets a legitimate one afterwards, so the watch could see one), and it records nothing.
    Returns its stderr."""
    port, out = free_port(), tmp_path / "refused.mcap"
    with open_as(pki / "site", "learner", port) as watcher:
        seen: list = []
        done = threading.Event()

        def watch() -> None:
            while not done.is_set():
                seen.extend(watcher.session.info.peers_zid())
                time.sleep(0.02)
        t = threading.Thread(target=watch, daemon=True)
        t.start()
        try:
            # A recorder that did join would record until stopped: the timeout is that failure.
            r = subprocess.run([sys.executable, "-m", "services.recorder", "--out", str(out), "--zenoh-port", str(port),
                                "--tls", str(tls_dir), *extra], cwd=ROOT, capture_output=True, text=True, timeout=30,
                               env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
        finally:
            done.set()
            t.join()
        assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
        assert "Traceback" not in r.stderr, r.stderr[-3000:]
        assert seen == [], "the refused recorder met the bus"
        with open_as(pki / "site", "viewer", port):
            wait_until(lambda: list(watcher.session.info.peers_zid()), 10, "the watcher meeting a legitimate peer")
    assert not out.exists()
    return r.stderr


def test_certs_are_signed_private_and_named(pki):
    site = pki / "site"
    for name in security.identities():
        assert stat.S_IMODE((site / f"{name}.key").stat().st_mode) == 0o600
        security.check_identity(site, name)
    assert stat.S_IMODE((site / "ca.key").stat().st_mode) == 0o600


def test_bad_identities_fail_clearly(pki, tmp_path):
    site = pki / "site"
    with pytest.raises(security.IdentityError, match="no certificate"):
        security.check_identity(site, "nobody")
    # a certificate from another CA, next to our CA
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "ca.pem").write_bytes((site / "ca.pem").read_bytes())
    for ext in ("pem", "key"):
        (mixed / f"learner.{ext}").write_bytes((pki / "foreign" / f"learner.{ext}").read_bytes())
    (mixed / "learner.key").chmod(0o600)
    with pytest.raises(security.IdentityError, match="not signed by"):
        security.check_identity(mixed, "learner")
    (mixed / "learner.key").chmod(0o644)
    with pytest.raises(security.IdentityError, match="readable by others"):
        security.check_identity(mixed, "learner")


def test_only_the_registry_producer_may_put(pki):
    port = free_port()
    site = pki / "site"
    with open_as(site, "actuator", port) as actuator:
        plans: list[str] = []
        actuator.subscribe(topics.PLAN_CANDIDATE, lambda m, meta: plans.append(m.name))
        with open_as(site, "viewer", port) as viewer:   # authenticated, but not a planner
            pub = viewer.publisher(topics.PLAN_CANDIDATE)
            assert pub.wait_matched(10)
            for _ in range(5):
                pub.put(tsc.Trajectory(name="from the viewer"))
            # ...and it may still engage the e-stop, which anyone authenticated may
            stops: list[str] = []
            actuator.subscribe(topics.ESTOP, lambda m, meta: stops.append(m.reason))
            estop = viewer.publisher(topics.ESTOP)
            assert estop.wait_matched(10)
            estop.put(tsc.EStop(engage=True, reason="viewer says stop"))
            wait_until(lambda: stops, 10, "the viewer's e-stop")
        with open_as(site, "learner", port) as learner:
            pub = learner.publisher(topics.PLAN_CANDIDATE)
            assert pub.wait_matched(10)
            pub.put(tsc.Trajectory(name="from the learner"))
            wait_until(lambda: plans, 10, "the learner's plan")
        # The learner's plan went after the viewer's five on the same subscription, in order:
        # had any of the viewer's passed, it would be here first.
        assert plans == ["from the learner"]


def test_a_foreign_ca_cannot_join(pki):
    port = free_port()
    with open_as(pki / "site", "actuator", port) as actuator:
        plans: list[str] = []
        actuator.subscribe(topics.PLAN_CANDIDATE, lambda m, meta: plans.append(m.name))
        with open_as(pki / "foreign", "learner", port) as intruder:
            pub = intruder.publisher(topics.PLAN_CANDIDATE)
            assert not pub.wait_matched(2.0)
            pub.put(tsc.Trajectory(name="intruder"))
            assert list(intruder.session.info.peers_zid()) == []
            assert actuator.alive() == {"actuator"}
        # A legitimate plan after the intruder's, on the same subscription: once it is here, the
        # intruder's would have been too.
        with open_as(pki / "site", "learner", port) as learner:
            pub = learner.publisher(topics.PLAN_CANDIDATE)
            assert pub.wait_matched(10)
            pub.put(tsc.Trajectory(name="learner"))
            wait_until(lambda: plans, 10, "the learner's plan")
        assert plans == ["learner"]


def test_lock_step_only_between_learner_and_sim(pki):
    port = free_port()
    site = pki / "site"
    with open_as(site, "sim", port) as sim, open_as(site, "viewer", port) as impostor:
        calls = {"sim": 0, "impostor": 0}

        def answer(who):
            def handler(req):
                calls[who] += 1
                return tsc.SimResetReply()
            return handler
        sim.serve(topics.SIM_RESET, answer("sim"))
        impostor.serve(topics.SIM_RESET, answer("impostor"))   # not the sim: must get no query
        with open_as(site, "learner", port) as learner:
            wait_until(lambda: learner.querier(topics.SIM_RESET, 2.0).matched(), 10, "the sim's queryable")
            for _ in range(3):
                learner.call(topics.SIM_RESET, tsc.SimResetRequest(), timeout=5.0)
        with open_as(site, "recorder", port) as other:      # nor may anyone else step the twin
            # Bus.call's own "nobody answered": the rules keep the query from every queryable. Not
            # zenoh's "Timeout" error reply, nor a handler's error: either means the query got through.
            no_reply = f"{topics.SIM_RESET}: no reply within 1.0 s (is the sim service running?)"
            with pytest.raises(TimeoutError, match=f"^{re.escape(no_reply)}$"):
                other.call(topics.SIM_RESET, tsc.SimResetRequest(), timeout=1.0)
        assert calls == {"sim": 3, "impostor": 0}


def test_a_forged_liveliness_token_is_dropped(pki):
    port = free_port()
    site = pki / "site"
    with open_as(site, "actuator", port) as actuator, open_as(site, "viewer", port) as viewer:
        wait_until(lambda: "viewer" in actuator.alive(), 10, "the viewer's own token")
        viewer.session.liveliness().declare_token(f"{topics.ALIVE}/sim")   # claims to be the twin
        # The real twin's token, declared after the forgery, is the marker: when the actuator sees
        # it, it would have seen the forged one too. Close the twin and only a forgery could remain.
        with open_as(site, "sim", port):
            wait_until(lambda: "sim" in actuator.alive(), 10, "the real twin's token")
        wait_until(lambda: "sim" not in actuator.alive(), 10, "the twin's token gone with it")
        assert actuator.alive() == {"actuator", "viewer"}


def test_a_service_process_runs_with_its_identity(pki, tmp_path):
    """The recorder as a real process, `--tls DIR`: its identity is its service name."""
    port = free_port()
    out = tmp_path / "r.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "services.recorder", "--out", str(out), "--zenoh-port", str(port),
                             "--tls", str(pki / "site")], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    try:
        with open_as(pki / "site", "learner", port) as learner:
            wait_until(lambda: "recorder" in learner.alive(), 30, "the recorder's token")
            pub = learner.publisher(topics.LEARNER_EPISODE)
            assert pub.wait_matched(10)
            for k in range(3):
                pub.put(tsc.LearnerEpisode(episode=k))
            status: list = []
            learner.subscribe(topics.RECORDER_STATUS, lambda m, meta: status.append(m))
            wait_until(lambda: status, 20, "the recorder's status, through TLS and the rules")
    finally:
        proc.terminate()
        out_text = proc.communicate(timeout=20)[0].decode(errors="replace")
    assert proc.returncode == 0, out_text[-3000:]
    episodes = [m for m in read_messages(out) if m.key == topics.LEARNER_EPISODE]
    assert [tsc.LearnerEpisode.FromString(m.data).episode for m in episodes] == [0, 1, 2]


@pytest.mark.parametrize("module, says", [("services.audit", "what the bus's access control refused"),
                                          ("services.operator", "engage or release the e-stop"),
                                          ("services.launch.deploy", "which services run on which host")])
def test_help(module, says):
    out = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0 and says in out.stdout.lower(), out.stdout + out.stderr


def test_an_identity_that_cannot_join_says_why(pki, tmp_path):
    """No certificate for the service's identity: exit 2 before any session, naming what is missing."""
    lonely = tmp_path / "lonely"
    security.make_certs(lonely, ["learner"])
    out = subprocess.run([sys.executable, "-m", "services.recorder", "--out", str(tmp_path / "r.mcap"),
                          "--zenoh-port", str(free_port()), "--tls", str(lonely)], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"recorder: cannot join the bus: identity 'recorder': no certificate at {lonely}/recorder.pem" in out.stderr
    assert "Traceback" not in out.stderr


def test_the_experiments_join_as_the_learner(tmp_path):
    """The experiments train, query the lock-step sim and publish tsc/learner/episode as the learner
    does, so their identity is the learner's (services/bus.py _service_name), not their folder's: with
    only the shelf's certificate they say the learner's is missing."""
    lonely = tmp_path / "lonely"
    security.make_certs(lonely, ["shelf"])
    out = subprocess.run([sys.executable, "-m", "experiments", "exp2", "--quick", "--remote-sim", "--out", str(tmp_path / "run"),
                          "--zenoh-port", str(free_port()), "--tls", str(lonely)], cwd=ROOT, capture_output=True,
                         text=True, timeout=120, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"learner: cannot join the bus: identity 'learner': no certificate at {lonely}/learner.pem" in out.stderr


def test_the_console_waits_for_the_actuator_not_for_any_subscriber(pki, start_service, zenoh_port):
    """The audit subscribes to the stop keys too, so with only the audit on the bus a stop's publisher
    matches: the console must still say that no actuator hears it, and send nothing (a console that
    met the audit before its link to the actuator was up once sent its stop to the audit alone)."""
    site = pki / "site"
    audit = start_service("services.audit", "--tls", str(site))
    audit.wait_for_output("audit: watching", timeout=60)
    out = subprocess.run([sys.executable, "-m", "services.operator", "estop", "--tls", str(site), "--wait", "3",
                          "--zenoh-port", str(zenoh_port)], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.returncode == 1, out.stdout + out.stderr
    assert "operator: no status from the actuator on tsc/actuator/status within 3 s" in out.stderr, out.stderr
    assert "sent" not in out.stdout


def test_only_an_operator_releases_and_the_audit_names_who_tried(pki, start_service, zenoh_port):
    """Actuator, audit and the operator console as real processes over TLS: the viewer may stop the
    drives but not release them, the operator may; the audit counts the one refused release exactly."""
    site = pki / "site"
    # The audit first, so that it holds the bus's meeting port and every console meets it before the
    # actuator: the console sends once it hears the actuator, and a refusal that reached only the
    # actuator (a console whose link to the audit was not up yet) is refused there but not audited.
    audit = start_service("services.audit", "--tls", str(site))
    audit.wait_for_output("audit: watching", timeout=60)
    start_service("emulators.drives")   # on the CAN bus, not the Zenoh bus: no identity needed
    act = start_service("services.actuator", "--no-twin", "--tls", str(site))
    act.wait_for_output("actuator: drives operation enabled", timeout=90)

    def console(command: str, *extra: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "services.operator", command, "--tls", str(site), "--wait", "5",
                               "--zenoh-port", str(zenoh_port), *extra], cwd=ROOT, capture_output=True, text=True,
                              timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))

    stop = console("estop", "--identity", "viewer", "--reason", "the viewer saw a hand")
    assert stop.returncode == 0 and "the actuator confirms: drives stopped" in stop.stdout, stop.stdout + stop.stderr
    act.wait_for_output("actuator: estop: the viewer saw a hand")
    refused = console("release", "--identity", "viewer")
    assert refused.returncode == 1 and "did not confirm the release" in refused.stderr, refused.stdout + refused.stderr
    audit.wait_for_output("audit: refused 'viewer' Put on tsc/actuator/release")
    released = console("release", "--reason", "cell clear")
    assert released.returncode == 0 and "e-stop released" in released.stdout, released.stdout + released.stderr
    act.wait_for_output("re-enabling after the viewer saw a hand (cell clear)")
    with open_as(site, "learner", zenoh_port) as learner:
        audits: list = []
        learner.subscribe(topics.AUDIT_STATUS, lambda m, meta: audits.append(m))
        wait_until(lambda: audits, 10, "the audit's status")
    denials = [(d.identity, d.action, d.key, d.count) for d in audits[-1].denials if d.key == topics.ESTOP_RELEASE]
    assert denials == [("viewer", "Put", topics.ESTOP_RELEASE, 1)], audits[-1]


def test_the_replay_plays_under_its_root_on_a_tls_bus_and_nowhere_else(pki, tmp_path):
    """The replay's identity may put under replay/ alone. As a real process with --tls and
    --prefix replay its messages arrive; its puts of a live key are dropped where they arrive (the
    shelf's own status after them is the marker); and without the prefix it says so, exit 2,
    before it joins (every message would be refused)."""
    from test_foundation import published, write_recording
    site, port = pki / "site", free_port()
    path = tmp_path / "r.mcap"
    write_recording(path, 30)
    replay = [sys.executable, "-m", "services.replay", str(path), "--zenoh-port", str(port), "--tls", str(site),
              "--delay", "30"]
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    with open_as(site, "viewer", port) as viewer:
        got: list[str] = []
        sub = viewer.session.declare_subscriber(f"{topics.REPLAY_ROOT}/**", lambda s: got.append(str(s.key_expr)))
        r = subprocess.run([*replay, "--prefix", topics.REPLAY_ROOT], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=90)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        n = published(r.stdout)
        wait_until(lambda: len(got) >= n, 30, f"{n} replayed messages through TLS and the rules")
        assert n == 30 and {k for k in got} == {f"replay/{k}" for k in
                                                ("tsc/shelf/status", "tsc/twin/task", "tsc/learner/episode")}
        sub.undeclare()

        status: list[int] = []
        viewer.subscribe(topics.SHELF_STATUS, lambda m, meta: status.append(m.frames_good))
        with open_as(site, "replay", port) as rp:
            pub = rp.publisher(topics.SHELF_STATUS)
            assert pub.wait_matched(10)
            for _ in range(5):
                pub.put(tsc.ShelfStatus(frames_good=666))
        with open_as(site, "shelf", port) as shelf:
            pub = shelf.publisher(topics.SHELF_STATUS)
            assert pub.wait_matched(10)
            pub.put(tsc.ShelfStatus(frames_good=1))
            wait_until(lambda: status, 10, "the shelf's own status")
        assert status == [1]

    r = subprocess.run(replay, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert "replay: on a TLS bus the identity 'replay' may put only under replay/ (no --prefix)" in r.stderr


# ---- the doors: what a person sees when a certificate, or none, is turned away -------------------

def test_a_certificate_naming_another_identity_stops_the_service(pki, tmp_path):
    """`sim.pem` that names 'viewer' (the viewer's certificate and key, renamed): the recorder started
    as the sim exits 2 before it joins, saying whom the certificate names."""
    site, misnamed = pki / "site", tmp_path / "misnamed"
    misnamed.mkdir()
    (misnamed / "ca.pem").write_bytes((site / "ca.pem").read_bytes())
    for ext in ("pem", "key"):
        (misnamed / f"sim.{ext}").write_bytes((site / f"viewer.{ext}").read_bytes())
    (misnamed / "sim.key").chmod(0o600)
    err = recorder_refused(pki, tmp_path, misnamed, "--identity", "sim")
    assert f"recorder: cannot join the bus: identity 'sim': {misnamed}/sim.pem names 'viewer'" in err, err


def test_an_expired_certificate_stops_the_service(pki, tmp_path):
    """A certificate our CA signed that expired yesterday: the recorder exits 2 before it joins,
    saying the dates it is valid for."""
    expired = tmp_path / "expired"
    before, after = expired_identity(pki / "site", expired, "recorder")
    err = recorder_refused(pki, tmp_path, expired)
    assert (f"recorder: cannot join the bus: identity 'recorder': {expired}/recorder.pem is valid only "
            f"{before:%Y-%m-%d} to {after:%Y-%m-%d}") in err, err


def test_an_expired_certificate_meets_no_peer_and_the_service_says_so(pki, tmp_path, start_service, zenoh_port):
    """A session of its own (no check_identity to stop it) presenting an expired certificate our CA
    signed: the TLS service refuses the handshake, says so in its output, and the session meets no
    peer; a session with a valid certificate meets the same service."""
    site, expired = pki / "site", tmp_path / "expired"
    expired_identity(site, expired, "viewer")
    rec = start_service("services.recorder", "--out", str(tmp_path / "r.mcap"), "--tls", str(site))
    rec.wait_for_output("recorder: recording", timeout=60)
    door = [f"tls/127.0.0.1:{zenoh_port}"]
    with raw_session(door, security.tls_config(expired, "viewer")) as intruder:
        assert peers_within(intruder, 3.0) == []
        wait_until(lambda: any("certificate expired" in line for line in tls_refusals(rec.output())), 10,
                   "the recorder's line for the expired certificate")
    with raw_session(door, security.tls_config(site, "viewer")) as viewer:
        assert peers_within(viewer, 20.0), "a valid certificate met no peer either"


def test_a_session_without_a_certificate_meets_no_peer_and_the_service_says_so(pki, tmp_path, start_service,
                                                                               zenoh_port):
    """TLS that checks the server with our CA but shows no certificate of its own (bench/intruder.py
    --nocert): the service refuses the handshake with zenoh's "peer sent no certificates" line in its
    output, and the session meets no peer; a session with a valid certificate meets the same service."""
    site = pki / "site"
    rec = start_service("services.recorder", "--out", str(tmp_path / "r.mcap"), "--tls", str(site))
    rec.wait_for_output("recorder: recording", timeout=60)
    door = [f"tls/127.0.0.1:{zenoh_port}"]
    nocert = {"root_ca_certificate": str((site / "ca.pem").resolve()), "verify_name_on_connect": False}
    with raw_session(door, nocert) as intruder:
        assert peers_within(intruder, 3.0) == []
        wait_until(lambda: any("zenoh_link_tls::unicast: peer sent no certificates" in line
                               for line in tls_refusals(rec.output())), 10, "the recorder's refused handshake")
    with raw_session(door, security.tls_config(site, "viewer")) as viewer:
        assert peers_within(viewer, 20.0), "a valid certificate met no peer either"


def test_a_plain_tcp_peer_on_a_tls_bus_meets_no_peer_and_its_puts_go_nowhere(pki):
    """Plain TCP to a TLS service's meeting port: no peer, and its e-stops (which anyone with a
    certificate may put) never arrive; a viewer's e-stop after them does."""
    port, site = free_port(), pki / "site"
    with open_as(site, "actuator", port) as actuator:
        stops: list[str] = []
        actuator.subscribe(topics.ESTOP, lambda m, meta: stops.append(m.reason))
        with raw_session([f"tcp/127.0.0.1:{port}"]) as intruder:
            assert peers_within(intruder, 3.0) == []
            for _ in range(5):
                intruder.put(topics.ESTOP, tsc.EStop(engage=True, reason="plain tcp").SerializeToString())
        with open_as(site, "viewer", port) as viewer:
            pub = viewer.publisher(topics.ESTOP)
            assert pub.wait_matched(10)
            pub.put(tsc.EStop(engage=True, reason="viewer"))
            wait_until(lambda: stops, 10, "the viewer's e-stop")
        assert stops == ["viewer"]


def test_a_gossiped_plain_tcp_address_does_not_lure_a_tls_session_into_a_plain_link(pki):
    """A peer with a valid certificate that also listens on plain TCP (a misconfigured host, say) gossips
    the address of a plain-TCP peer it met: a TLS session (transport/link/protocols: tls only) never
    links to that peer, though both meet the go-between."""
    port, side, site = free_port(), free_port(), pki / "site"
    with open_as(site, "actuator", port) as actuator, \
            raw_session([f"tls/127.0.0.1:{port}"], security.tls_config(site, "viewer"),
                        listen=[f"tcp/127.0.0.1:{side}"]) as between:
        wait_until(lambda: between.info.zid() in list(actuator.session.info.peers_zid()), 20,
                   "the actuator meeting the go-between")
        # the plain peer listens too: its address is what the go-between gossips
        with raw_session([f"tcp/127.0.0.1:{side}"], listen=["tcp/127.0.0.1:0"]) as plain:
            wait_until(lambda: between.info.zid() in list(plain.info.peers_zid()), 20, "the plain peer meeting "
                       "the go-between")
            deadline = time.monotonic() + 3.0     # a lured link came within 0.1 s here
            while time.monotonic() < deadline:
                assert plain.info.zid() not in list(actuator.session.info.peers_zid()), "lured into plain TCP"
                time.sleep(0.05)
