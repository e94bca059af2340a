"""Signed approvals (services/signing.py): the twin's signature, not the link, is what lets a plan play.

The unit tests sign and check real verdicts with the project's CA; the others start the emulated
drives and the actuator as real processes, forge approvals for a real candidate from every place a
forger could stand (another identity on a TLS bus, any peer on a bus without access control, a
zenoh router between trainer and robot), and read from the CAN frames that nothing moved until the
twin's own signed approval came, which then does move the drives (so each test can fail).
"""
from __future__ import annotations

import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from conftest import ROOT, LaunchRun, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import security, signing
from services.actuator.approval import ApprovalMatcher
from services.bus import Bus, free_port, make_config
from test_security import open_as
from test_plan_verifier import CFG, STARTUP_S, CanTargets, Inbox, demo_plan
from twin.plan_check import plan_digest
from twin.recording import McapFile, ReadStats, read_messages


def verdict_for(plan: tsc.Trajectory, approved: bool = True, **fields) -> tsc.PlanVerdict:
    """A fresh verdict on `plan` for the actuator's robot config, as the twin would issue it."""
    return tsc.PlanVerdict(plan_name=plan.name, plan_sha256=plan_digest(plan), approved=approved, robot=CFG.name,
                           issued_unix_ns=time.time_ns(), valid_for_s=60.0, **fields)


def sim_signed(pki: Path, v: tsc.PlanVerdict) -> tsc.PlanVerdict:
    return signing.VerdictSigner.from_dir(pki / "site").sign(v)


# ---- the signature itself ---------------------------------------------------------------

def test_a_signed_verdict_checks_out_and_any_edit_breaks_it(pki):
    verifier = signing.VerdictVerifier.from_file(pki / "site" / "ca.pem")
    v = sim_signed(pki, verdict_for(demo_plan(), reasons=[], verify_s=0.05))
    v.verified.points.add(t_s=0.0, positions_rad=[0.1, 0.2])
    v = sim_signed(pki, v)
    wire = tsc.PlanVerdict.FromString(v.SerializeToString())   # as a subscriber or a recording has it
    assert verifier.check(wire) == "sim"

    edits = {"digest": lambda w: setattr(w, "plan_sha256", "0" * 64),
             "approval": lambda w: setattr(w, "approved", False),
             "robot": lambda w: setattr(w, "robot", "another_robot"),
             "issue time": lambda w: setattr(w, "issued_unix_ns", w.issued_unix_ns + 1),
             "validity": lambda w: setattr(w, "valid_for_s", 3600.0),
             "reasons": lambda w: w.reasons.append("looks fine"),
             "verified path": lambda w: w.verified.points[0].positions_rad.__setitem__(0, 0.3)}
    for what, edit in edits.items():
        w = tsc.PlanVerdict.FromString(v.SerializeToString())
        edit(w)
        with pytest.raises(signing.SignatureError, match="does not match the verdict"):
            verifier.check(w)
        assert what   # (named for the failure's traceback)

    unsigned = verdict_for(demo_plan())
    with pytest.raises(signing.SignatureError, match="unsigned"):
        verifier.check(unsigned)
    by_viewer = signing.VerdictSigner.from_dir(pki / "site", "viewer").sign(verdict_for(demo_plan()))
    with pytest.raises(signing.SignatureError, match="signed by 'viewer', which may not approve plans"):
        verifier.check(by_viewer)
    foreign = signing.VerdictSigner.from_dir(pki / "foreign").sign(verdict_for(demo_plan()))
    with pytest.raises(signing.SignatureError, match="not issued by"):
        verifier.check(foreign)
    liar = sim_signed(pki, verdict_for(demo_plan()))
    liar.signature.signer = "operator"
    with pytest.raises(signing.SignatureError, match="its certificate names 'sim'"):
        verifier.check(liar)
    old = verdict_for(demo_plan())
    old.issued_unix_ns = time.time_ns() - 2 * 86400 * 10**9
    old = sim_signed(pki, old)   # signed, but issued before the certificate was
    with pytest.raises(signing.SignatureError, match="outside its signer's certificate's validity"):
        verifier.check(old)


def test_an_expired_twin_certificate_signs_nothing_that_counts(pki, tmp_path):
    """A sim key whose certificate has run out: its signatures are refused for verdicts issued now."""
    site = pki / "site"
    ca_key = serialization.load_pem_private_key((site / "ca.key").read_bytes(), None)
    ca = x509.load_pem_x509_certificate((site / "ca.pem").read_bytes())
    sim_cert = x509.load_pem_x509_certificate((site / "sim.pem").read_bytes())
    now = datetime.datetime.now(datetime.timezone.utc)
    expired = (x509.CertificateBuilder().subject_name(sim_cert.subject).issuer_name(ca.subject)
               .public_key(sim_cert.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(days=30)).not_valid_after(now - datetime.timedelta(days=1))
               .sign(ca_key, hashes.SHA256()))
    key = serialization.load_pem_private_key((site / "sim.key").read_bytes(), None)
    signer = signing.VerdictSigner("sim", key, expired.public_bytes(serialization.Encoding.DER))
    with pytest.raises(signing.SignatureError, match="outside its signer's certificate's validity"):
        signing.VerdictVerifier.from_file(site / "ca.pem").check(signer.sign(verdict_for(demo_plan())))


def test_the_gate_keeps_only_signed_verdicts(pki):
    """A forgery is refused as it arrives: it neither approves the candidate nor displaces the twin's
    own verdict, and the candidate waits on for the real one."""
    gate = ApprovalMatcher(CFG.name, verifier=signing.VerdictVerifier.from_file(pki / "site" / "ca.pem"))
    plan = demo_plan()
    assert gate.candidate(plan, time.time_ns()) == []
    forged = gate.verdict(verdict_for(plan))                     # unsigned approval
    assert [(d.verdict_only, "unsigned" in d.refused) for d in forged] == [(True, True)]
    rejection = signing.VerdictSigner.from_dir(pki / "site", "viewer").sign(verdict_for(plan, approved=False))
    assert gate.verdict(rejection)[0].verdict_only and gate.waiting == 1 and gate.verdicts_refused == 2
    (played,) = gate.verdict(sim_signed(pki, verdict_for(plan)))
    assert not played.refused and played.digest == plan_digest(plan) and gate.label == "twin, signed"
    # And the other way round: the twin's approval first, then a forged rejection, then the candidate.
    again = demo_plan("again")
    assert gate.verdict(sim_signed(pki, verdict_for(again))) == []
    gate.verdict(signing.VerdictSigner.from_dir(pki / "site", "viewer").sign(verdict_for(again, approved=False)))
    (played,) = gate.candidate(again, time.time_ns())
    assert not played.refused


# ---- the gate in the running actuator ----------------------------------------------------

class Robot:
    """The drives and the actuator as real processes, watched from one test session."""

    def __init__(self, session: Bus, start_service, *act_args: str):
        self.statuses = Inbox(session, topics.ACTUATOR_STATUS)
        self.can = CanTargets(session)
        start_service("emulators.drives").wait_for_output("CiA 402 drives (nodes", timeout=60)
        self.act = start_service("services.actuator", *act_args)
        self.act.wait_for_output("actuator: drives operation enabled", timeout=STARTUP_S)
        self.statuses.wait(lambda s: s.mode == "idle", "the actuator idle")
        wait_until(lambda: self.can.count() > 0, 30, "the actuator's CAN frames")

    def still(self) -> dict[int, set[int]]:
        """The drives' targets now, once 0.2 s more of frames came: one target per drive means still."""
        n = self.can.count()
        wait_until(lambda: self.can.count() > n + 6 * 50, 30, "0.2 s more of CAN frames")
        return self.can.targets()

    def plays(self, plan: tsc.Trajectory) -> None:
        done = self.statuses.wait(lambda s: s.mode == "done" and s.plan == plan.name, f"{plan.name} to play", 60)
        assert done.plans_done == 1 and done.plan_sha256 == plan_digest(plan)
        moved = self.can.targets()
        assert all(len(moved[n]) > 10 for n in (1, 4)), "the approved plan did not move the drives"


def publisher(session: Bus, key: str):
    pub = session.publisher(key)
    assert pub.wait_matched(20), f"no subscriber of {key}"
    return pub


def test_on_a_tls_bus_a_fresh_forged_approval_moves_nothing_and_is_audited(pki, start_service, zenoh_port, tmp_path):
    """The viewer (authenticated, not the twin) approves the learner's real candidate with a fresh
    verdict while the drives are enabled and not stopped: the access control drops it, the audit names
    it, and nothing moves. Then the twin's signed approval plays the same candidate. The recording of
    it all proves that (`tsc verify`), and a hand-edited copy of it does not."""
    site = pki / "site"
    audit = start_service("services.audit", "--tls", str(site))
    audit.wait_for_output("audit: watching", timeout=60)
    mcap = tmp_path / "run.mcap"
    recorder = start_service("services.recorder", "--out", str(mcap), "--tls", str(site))
    recorder.wait_for_output("recording to", timeout=60)
    with open_as(site, "learner", zenoh_port) as learner:
        robot = Robot(learner, start_service, "--tls", str(site), "--approval-wait", "60")
        robot.act.wait_for_output("actuator: plan gate: only verdicts signed by sim under")
        start = robot.can.targets()
        plan = demo_plan("real")
        publisher(learner, topics.PLAN_CANDIDATE).put(plan)
        robot.statuses.wait(lambda s: s.plans_waiting == 1, "the candidate waiting for the twin")
        with open_as(site, "viewer", zenoh_port) as viewer:
            forged = publisher(viewer, topics.PLAN_VERDICT)
            forged.put(verdict_for(plan))                                        # fresh, unsigned
            forged.put(signing.VerdictSigner.from_dir(site, "viewer").sign(verdict_for(plan)))   # signed, not the twin
            audit.wait_for_output(f"audit: refused 'viewer' Put on {topics.PLAN_VERDICT}", timeout=30)
        assert robot.still() == start, "a forged approval moved a drive"
        st = robot.statuses.items[-1][0]
        assert st.mode == "idle" and not st.estop and st.plans_done == 0 and st.plans_waiting == 1, st

        with open_as(site, "sim", zenoh_port) as sim:
            publisher(sim, topics.PLAN_VERDICT).put(sim_signed(pki, verdict_for(plan)))
            robot.plays(plan)
        assert robot.statuses.items[-1][0].gate == "twin, signed"
    assert recorder.stop() == 0, recorder.output()[-3000:]
    check_recording(mcap, site, plan)


def tsc_verify(path: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "TSC_TLS_DIR"}
    return subprocess.run([sys.executable, "-m", "services.tsc", "verify", str(path), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, env=dict(env, PYTHONPATH=str(ROOT)))


def rewrite(src: Path, dst: Path, edit) -> Path:
    """A hand-edited copy of a recording: every message through edit(key, data) -> data, metadata kept."""
    stats = ReadStats(str(src))
    out = McapFile(dst)
    for m in read_messages(src, stats):
        out.write(m.key, topics.topic(m.key), edit(m.key, m.data), m.log_time, m.publish_time, m.sequence)
    for name, values in stats.metadata.items():
        out.metadata(name, values)
    out.close()
    return dst


def check_recording(mcap: Path, site: Path, plan: tsc.Trajectory) -> None:
    ok = tsc_verify(mcap, "--ca", str(site / "ca.pem"))
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert f"plan 'real' ({plan_digest(plan)[:12]}): ok" in ok.stdout and "approved by 'sim' (signature valid)" in ok.stdout
    assert "every played plan was approved (1), and played as approved" in ok.stdout, ok.stdout
    own = tsc_verify(mcap)   # no --ca: the CA the recorder wrote into the file, said as such
    assert own.returncode == 0 and "the CA recorded in the file" in own.stdout, own.stdout + own.stderr

    def longer_validity(key: str, data: bytes) -> bytes:
        if key != topics.PLAN_VERDICT:
            return data
        v = tsc.PlanVerdict.FromString(data)
        v.valid_for_s = 3600.0
        return v.SerializeToString()
    edited = tsc_verify(rewrite(mcap, mcap.with_name("edited.mcap"), longer_validity), "--ca", str(site / "ca.pem"))
    assert edited.returncode == 1, edited.stdout + edited.stderr
    assert f"1 of 1 played plans NOT proven approved: 'real' ({plan_digest(plan)[:12]})" in edited.stdout
    assert "does not match the verdict (altered after it was signed)" in edited.stdout, edited.stdout

    def nudge_one_setpoint(key: str, data: bytes, seen=[0]) -> bytes:
        if key != topics.ACTUATOR_COMMAND:
            return data
        js = JointStates.FromString(data)
        seen[0] += 1
        if abs(js.joints[0].position) > 0.05 and seen[0] % 7 == 0:   # mid-plan, now and then
            js.joints[0].position += 0.01
        return js.SerializeToString()
    nudged = tsc_verify(rewrite(mcap, mcap.with_name("nudged.mcap"), nudge_one_setpoint), "--ca", str(site / "ca.pem"))
    assert nudged.returncode == 1 and "the set-points left the approved plan by up to 0.573 deg" in nudged.stdout, \
        nudged.stdout + nudged.stderr


def test_without_access_control_only_the_twins_signature_counts(pki, start_service, zenoh_port):
    """Plain TCP, no rules: any peer's verdict reaches the actuator. With the deployment's CA
    (--approval-ca) it refuses each forgery as it arrives, counts and names it, and nothing moves."""
    site = pki / "site"
    with Bus.open("test", make_config(port=zenoh_port)) as bus:
        robot = Robot(bus, start_service, "--approval-ca", str(site / "ca.pem"), "--approval-wait", "60")
        start = robot.can.targets()
        plan = demo_plan("real")
        publisher(bus, topics.PLAN_CANDIDATE).put(plan)
        robot.statuses.wait(lambda s: s.plans_waiting == 1, "the candidate waiting for the twin")
        altered = sim_signed(pki, verdict_for(plan, approved=False, reasons=["palms off the grips"]))
        altered.approved = True   # the twin's rejection, turned into an approval
        del altered.reasons[:]
        forgeries = [verdict_for(plan),
                     signing.VerdictSigner.from_dir(site, "viewer").sign(verdict_for(plan)),
                     signing.VerdictSigner.from_dir(pki / "foreign").sign(verdict_for(plan)),
                     altered]
        verdicts = publisher(bus, topics.PLAN_VERDICT)
        for v in forgeries:
            verdicts.put(v)
        st = robot.statuses.wait(lambda s: s.verdicts_refused == len(forgeries), "the forgeries refused")
        assert "does not match the verdict" in st.last_rejection, st.last_rejection   # the last one sent
        out = robot.act.output()
        for why in ("unsigned", "signed by 'viewer', which may not approve plans", "not issued by",
                    "altered after it was signed"):
            assert "actuator: refused a verdict approving plan 'real'" in out and why in out, (why, out[-3000:])
        assert robot.still() == start, "a forged approval moved a drive"
        assert robot.statuses.items[-1][0].plans_done == 0

        verdicts.put(sim_signed(pki, verdict_for(plan)))
        robot.plays(plan)


def client_config(path: Path, router: str) -> Path:
    """A zenoh client of one router, as a site's services join it (services/router)."""
    path.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [router]},
                                "scouting": {"multicast": {"enabled": False}}}))
    return path


@pytest.mark.soak   # ~20 s, and routers are a deployment's choice: make soak (CI runs it after make test)
def test_through_a_router_plans_still_need_the_twins_signature(pki, start_service, zenoh_port, tmp_path):
    """Trainer and robot each a zenoh client of one router (a real process): the router may put
    anything (it forwards), so the rules alone would pass its forgery. A forged approval injected at the
    router (a session holding the router's certificate) is refused by the actuator; the real twin's
    signed approval, through the same router, plays."""
    site = pki / "site"
    rport = free_port()
    endpoint = f"tls/127.0.0.1:{rport}"
    router = start_service("services.router", "--listen", endpoint, "--tls", str(site))
    router.wait_for_output(f"router: routing on {endpoint} as 'router'", timeout=60)
    client = str(client_config(tmp_path / "client.json5", endpoint))

    def joined(name: str) -> Bus:
        return Bus.open(name, make_config(config_file=client, tls_dir=site, identity=name))

    with joined("learner") as learner:
        robot = Robot(learner, start_service, "--zenoh-config", client, "--tls", str(site), "--approval-wait", "60")
        start = robot.can.targets()
        plan = demo_plan("real")
        publisher(learner, topics.PLAN_CANDIDATE).put(plan)
        robot.statuses.wait(lambda s: s.plans_waiting == 1, "the candidate through the router")
        with joined("router") as at_the_router:
            forged = publisher(at_the_router, topics.PLAN_VERDICT)
            forged.put(verdict_for(plan))
            forged.put(signing.VerdictSigner.from_dir(site, "router").sign(verdict_for(plan)))
            st = robot.statuses.wait(lambda s: s.verdicts_refused == 2, "the router's forgeries refused")
        assert "signed by 'router', which may not approve plans" in st.last_rejection, st.last_rejection
        assert robot.still() == start, "an approval forged at the router moved a drive"

        sim = start_service("services.sim", "--no-mirror", "--zenoh-config", client, "--tls", str(site))
        sim.wait_for_output("plan check on, signed", timeout=STARTUP_S)
        verdicts = Inbox(learner, topics.PLAN_VERDICT)
        wait_until(lambda: "sim" in learner.alive(), 30, "the twin through the router")
        publisher(learner, topics.PLAN_CANDIDATE).put(plan)   # again: the twin verifies what it hears
        v = verdicts.wait(lambda v: v.plan_sha256 == plan_digest(plan), "the twin's verdict", 60)
        assert v.approved and v.signature.signer == "sim", v.reasons
        robot.plays(plan)


@pytest.mark.soak   # a whole `make up TLS=1` (1-3 min): make soak
@pytest.mark.timeout(900)
def test_a_make_up_tls_recording_proves_its_plan(tmp_path):
    """`make up TLS=1`'s own recording: tsc verify says its plan was approved by the twin's signature and
    played as approved; a copy whose verdict was edited (a better wheel angle) fails, naming the plan."""
    certs, out = tmp_path / "certs", tmp_path / "up"
    run = LaunchRun("up", ["--tls", str(certs), "--out-dir", str(out), "--no-viewer"], free_port(), env={"BUDGET": ""})
    try:
        rc = run.wait(720)
    finally:
        run.kill()
    assert rc == 0 and "plan_gate                        twin, signed" in run.log, run.log[-4000:]
    (mcap,) = out.glob("*.mcap")
    stats = ReadStats(str(mcap))
    for _ in read_messages(mcap, stats):
        pass
    assert stats.metadata["tsc.recording"]["plan_gate"] == "twin, signed", stats.metadata["tsc.recording"]
    ok = tsc_verify(mcap, "--ca", str(certs / "ca.pem"))
    assert ok.returncode == 0 and "every played plan was approved (1), and played as approved" in ok.stdout, \
        ok.stdout + ok.stderr
    (name,) = {tsc.PlanVerdict.FromString(m.data).plan_name for m in read_messages(mcap) if m.key == topics.PLAN_VERDICT}

    def better_wheel(key: str, data: bytes) -> bytes:
        if key != topics.PLAN_VERDICT:
            return data
        v = tsc.PlanVerdict.FromString(data)
        v.final_wheel_rad = v.wheel_target_rad
        return v.SerializeToString()
    edited = tsc_verify(rewrite(mcap, tmp_path / "edited.mcap", better_wheel), "--ca", str(certs / "ca.pem"))
    assert edited.returncode == 1 and f"1 of 1 played plans NOT proven approved: {name!r}" in edited.stdout, \
        edited.stdout + edited.stderr


def test_the_router_says_what_it_is_and_why_it_cannot_route(tmp_path):
    """--help names its job; an identity it has no certificate for: exit 2, the reason, no Traceback."""
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-m", "services.router", "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, env=env)
    assert out.returncode == 0 and "a zenoh router for one site" in out.stdout.lower(), out.stdout + out.stderr
    security.make_certs(tmp_path / "lonely", ["sim"])
    out = subprocess.run([sys.executable, "-m", "services.router", "--zenoh-port", str(free_port()), "--tls",
                          str(tmp_path / "lonely")], cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stdout + out.stderr
    assert f"router: cannot route: identity 'router': no certificate at {tmp_path / 'lonely'}/router.pem" in out.stderr
