"""`tsc verify FILE.mcap`: proof from a recording that every plan the drives played was approved.

A recording holds the candidates (tsc/plan/candidate), the twin's signed verdicts (tsc/plan/verdict),
the actuator's status (which plan it plays, by digest) and every set-point it sent (tsc/actuator/
command, one per cycle). For each plan the status says was played:

1. approved: a verdict on its digest that approves it, signed by the twin's certificate from the
   deployment's CA (services/signing.py), issued before the plan started and still valid then;
2. what was played: the recorded candidate with that digest (its digest recomputed from its content),
   made into set-points as the actuator makes them (resampled to its cycle, through its SetpointGuard),
   is what was sent, cycle by cycle, to the last bit (a ramp-in before it is the actuator's).

It says, plan by plan, who approved what and what was played, and exits 1 if any played plan lacks a
valid approval or left the approved path; 2 if the file or the CA cannot be read. The CA is --ca, else
--tls DIR's ca.pem (env TSC_TLS_DIR), else the one the recorder wrote into the file; only the first two prove
anything against a forger who can rewrite the whole file, so the last is said as such.
Mirror-mode motion follows the twin's live poses, not plans: it is reported, not judged.
"""
from __future__ import annotations

import argparse
import datetime
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.signing import CLOCK_SKEW_S, MAX_AGE_S, SignatureError, VerdictVerifier
from twin.plan_check import PlanRejected, plan_digest, validate_plan
from twin import robot_config
from twin.recording import META_CA, META_RECORDING, NotMcapError, ReadStats, read_messages
from twin.robot_config import RobotConfig
from twin.setpoint_guard import SetpointGuard
from twin.trajectory import resample

TOLERANCE_RAD = 1e-6            # set-points are the resampled plan's own doubles: any real edit is far above


@dataclass
class Play:
    """One plan the actuator's status says it played."""
    digest: str
    name: str
    first_status_ns: int
    verdict: str = ""              # what approved it, or why nothing did
    approved_by: str = ""
    played: str = ""               # how the set-points compare with the approved plan
    ok: bool = False


@dataclass
class Recording:
    candidates: dict[str, tsc.Trajectory] = field(default_factory=dict)   # recomputed digest -> plan
    verdicts: list[tsc.PlanVerdict] = field(default_factory=list)
    statuses: list[tuple[int, tsc.ActuatorStatus]] = field(default_factory=list)
    names: list[str] = field(default_factory=list)                         # command joint names
    stamps: list[int] = field(default_factory=list)                        # command stamps (ns)
    seqs: list[int] = field(default_factory=list)                          # command seq: one per cycle
    rows: list[list[float]] = field(default_factory=list)                  # command set-points
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    undecodable: int = 0


def read(path: Path) -> tuple[Recording, ReadStats]:
    rec, stats = Recording(), ReadStats(str(path))
    for m in read_messages(path, stats):
        try:
            if m.key == topics.PLAN_CANDIDATE:
                traj = tsc.Trajectory.FromString(m.data)
                rec.candidates.setdefault(plan_digest(traj), traj)
            elif m.key == topics.PLAN_VERDICT:
                rec.verdicts.append(tsc.PlanVerdict.FromString(m.data))
            elif m.key == topics.ACTUATOR_STATUS:   # the actuator's own stamp: the clock of its set-points
                rec.statuses.append((m.publish_time or m.log_time, tsc.ActuatorStatus.FromString(m.data)))
            elif m.key == topics.ACTUATOR_COMMAND:
                js = JointStates.FromString(m.data)
                names = [j.name for j in js.joints]
                if rec.names and names != rec.names:
                    rec.undecodable += 1
                    continue
                rec.names = names
                rec.stamps.append(js.timestamp.ToNanoseconds() or m.publish_time)
                rec.seqs.append(m.sequence)
                rec.rows.append([j.position for j in js.joints])
        except Exception:   # noqa: BLE001 (a payload that does not decode is counted, and the rest read)
            rec.undecodable += 1
    rec.metadata = stats.metadata
    return rec, stats


def plays(statuses: list[tuple[int, tsc.ActuatorStatus]]) -> list[Play]:
    """Each plan the status shows playing, once per play; a plan short enough to start and end between
    two statuses shows only as plans_done counting up, with its digest."""
    out: list[Play] = []
    current: tuple[str, int] | None = None     # (digest, plans_done) of the play in progress
    done = statuses[0][1].plans_done if statuses else 0
    for t, st in statuses:
        if st.mode == "plan" and st.plan_sha256:
            if current != (st.plan_sha256, st.plans_done):
                current = (st.plan_sha256, st.plans_done)
                out.append(Play(st.plan_sha256, st.plan, t))
        elif st.plans_done > done and st.plan_sha256 and current != (st.plan_sha256, st.plans_done - 1):
            out.append(Play(st.plan_sha256, st.plan, t))
        if st.mode != "plan":
            current = None
        done = max(done, st.plans_done)
    return out


def judge_approval(play: Play, verdicts: list[tsc.PlanVerdict], verifier: VerdictVerifier | None,
                   started_ns: int) -> tuple[bool, str]:
    """The verdict that approved this play, or every reason none did."""
    mine = [v for v in verdicts if v.plan_sha256 == play.digest]
    if not mine:
        return False, "no verdict names its digest"
    why = []
    for v in reversed(mine):   # the newest first: the one the actuator met last
        if not v.approved:
            why.append("the twin rejected it: " + ("; ".join(v.reasons) or "no reason given"))
            continue
        if verifier is None:
            why.append("approved, but no CA to check the signature against (pass --ca)")
            continue
        try:
            signer = verifier.check(v)
        except SignatureError as e:
            why.append(str(e))
            continue
        age = (started_ns - v.issued_unix_ns) / 1e9
        limit = v.valid_for_s or MAX_AGE_S
        if not (-CLOCK_SKEW_S <= age <= limit):   # (a NaN validity fails this too)
            why.append(f"approved by {signer!r}, but played {age:.1f} s after it was issued (valid {limit:g} s)")
            continue
        play.approved_by = signer
        return True, (f"approved by {signer!r} (signature valid) for robot {v.robot!r}, issued "
                      f"{stamp(v.issued_unix_ns)}, valid {v.valid_for_s:g} s; started {age:.1f} s after")
    return False, "; ".join(dict.fromkeys(why))


def judge_played(play: Play, rec: Recording, stamps: np.ndarray, seqs: np.ndarray, rows: np.ndarray,
                 cfg: RobotConfig) -> tuple[bool, str, int]:
    """Whether the set-points sent for this play are the recorded candidate's, as the actuator makes
    them; also the play's start stamp.

    The actuator resamples the plan to its cycle (twin.trajectory.resample) and sends each row through
    its SetpointGuard (twin/setpoint_guard.py), which keeps the drives' velocity and acceleration
    limits (at a plan's start from rest it may lag the plan by a fraction of a degree). The same code
    from the two set-points before the start gives the set-points the approved plan must have produced,
    to the last bit. One command goes out per cycle, so the bus's sequence number counts cycles: a
    late cycle or a command the recorder lost shifts nothing."""
    traj = rec.candidates.get(play.digest)
    if traj is None:
        return False, "no recorded candidate has this digest: what was played cannot be compared", play.first_status_ns
    if len(rows) < 3 or rec.names != list(cfg.joint_names):
        return False, (f"the recorded set-points are not for robot {cfg.name!r}'s joints (pass --robot)"
                       if len(rows) >= 3 else "too few set-points recorded"), play.first_status_ns
    try:
        valid = validate_plan(traj, rec.names)
    except PlanRejected as e:
        return False, f"the candidate does not fit the drives: {e}", play.first_status_ns
    plan_rows = resample(valid, rows[0], cfg.cycle_s)[:, valid.joint_index]
    first = plan_rows[0]
    # The plan's first row is looked for from a little before the play's first status to well after it
    # (a ramp-in comes first). Where the drives held that pose for a while, the start is the row that
    # puts the plan's first move where the set-points first moved (the guard moves in the same cycle).
    window = np.nonzero((stamps >= play.first_status_ns - 5e9) & (stamps <= play.first_status_ns + 60e9))[0]
    at_first = [int(i) for i in window if i >= 2 and np.max(np.abs(rows[i, valid.joint_index] - first)) <= TOLERANCE_RAD]
    moving = np.nonzero(np.max(np.abs(plan_rows - first), axis=1) > TOLERANCE_RAD)[0]
    m = int(moving[0]) if len(moving) else 0
    starts: list[int] = []
    for run in np.split(np.asarray(at_first), np.nonzero(np.diff(at_first) != 1)[0] + 1) if at_first else []:
        a, b = int(run[0]), int(run[-1])
        s = min(max(b + 1 - m, a), b)
        starts += [i for i in (s - 1, s + 1, s) if a <= i <= b]   # tried from the last: s first
    def played_from(i: int, n: int) -> tuple[float, float, int, int, int]:
        """(worst deviation from the guarded plan, worst guard lag behind the plan itself, compared,
        missing, guard-limited cycles) over the first n rows of a play starting at row i."""
        desired = resample(valid, rows[i - 1], cfg.cycle_s)[:n]
        guard = SetpointGuard(cfg, rows[i - 1])
        guard.tracking(rows[i - 2], rows[i - 1])
        sent = np.array([guard.step(d) for d in desired])
        end = int(np.searchsorted(seqs, seqs[i] + len(desired)))
        k = seqs[i:end] - seqs[i]
        dev = float(np.max(np.abs(rows[i:end] - sent[k])))
        lag = float(np.max(np.abs(sent - desired)[:, valid.joint_index]))
        return dev, lag, end - i, len(desired) - len(np.unique(k)), guard.limited

    best: tuple[int, tuple] | None = None
    for i in reversed(starts[-30:]):
        if played_from(i, 50)[0] > TOLERANCE_RAD:   # a cheap look at the first 0.2 s
            continue
        tried = (i, played_from(i, 10**9))
        if best is None or tried[1][0] < best[1][0]:
            best = tried
        if best[1][0] <= TOLERANCE_RAD:
            break
    if best is None:
        return False, "the set-points never followed the approved plan from its first point", play.first_status_ns
    i, (dev, lag, compared, missing, limited) = best
    n = compared + missing
    gaps = f", {missing} not recorded" if missing else ""
    if dev > TOLERANCE_RAD:
        return False, (f"the set-points left the approved plan by up to {np.degrees(dev):.3f} deg "
                       f"({compared} of {n} compared{gaps})"), int(stamps[i])
    guard = (f"; the guard kept the drives' limits in {limited} cycles, at most {np.degrees(lag):.3f} deg behind the "
             "plan" if limited else "")
    return True, f"{compared} of {n} set-points as the approved plan makes them{gaps}{guard}", int(stamps[i])


def stamp(ns: int) -> str:
    return datetime.datetime.fromtimestamp(ns / 1e9, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def choose_ca(arg: str | None, tls_dir: str | None, rec: Recording) -> tuple[VerdictVerifier | None, str]:
    """The CA to check against and where it came from (SignatureError: unreadable)."""
    if arg:
        return VerdictVerifier.from_file(Path(arg)), arg
    if tls_dir and (Path(tls_dir) / "ca.pem").is_file():
        return VerdictVerifier.from_file(Path(tls_dir) / "ca.pem"), f"{tls_dir}/ca.pem (--tls / TSC_TLS_DIR)"
    pem = rec.metadata.get(META_RECORDING, {}).get(META_CA)
    if pem:
        return (VerdictVerifier.from_pem(pem.encode(), source="the CA recorded in the file"),
                "the CA recorded in the file (proves the file is consistent; pass --ca to check it against yours)")
    return None, "none (pass --ca: without it no signature can be checked)"


def verify(path: Path, ca: str | None = None, robot: str | None = None, tls_dir: str | None = None) -> dict:
    cfg = robot_config.load(robot) if robot else robot_config.load()
    rec, stats = read(path)
    if stats.bytes_read == 0 and stats.error:
        raise OSError(f"{path}: not a readable MCAP file ({stats.error})")
    verifier, ca_from = choose_ca(ca, tls_dir, rec)
    stamps, rows = np.asarray(rec.stamps, dtype=np.int64), np.asarray(rec.rows, dtype=float)
    seqs = np.asarray(rec.seqs, dtype=np.int64)
    order = np.argsort(seqs, kind="stable")
    stamps, seqs, rows = stamps[order], seqs[order], rows[order] if len(rows) else rows
    played = plays(rec.statuses)
    for p in played:
        same, p.played, started = judge_played(p, rec, stamps, seqs, rows, cfg)
        approved, p.verdict = judge_approval(p, rec.verdicts, verifier, started)
        p.ok = same and approved
    signed_ok = 0
    for v in rec.verdicts:
        try:
            if verifier is not None:
                verifier.check(v)
                signed_ok += 1
        except SignatureError:
            pass
    mirror = sum(1 for _, st in rec.statuses if st.mode == "mirror")
    return {"file": str(path), "complete": stats.complete, "ca": ca_from,
            "candidates": len(rec.candidates), "verdicts": len(rec.verdicts),
            "approvals": sum(v.approved for v in rec.verdicts), "signatures_valid": signed_ok,
            "undecodable": rec.undecodable, "mirror_statuses": mirror,
            "plays": [p.__dict__ for p in played], "ok": all(p.ok for p in played)}


def cmd_verify(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if not path.is_file():
        print(f"tsc verify: {path} is not a file", flush=True)
        return 2
    try:
        report = verify(path, args.ca, args.robot, args.tls)
    except (OSError, SignatureError, NotMcapError) as e:
        print(f"tsc verify: {e}", flush=True)
        return 2
    if args.json:
        print(json.dumps(report, indent=1))
        return 0 if report["ok"] else 1
    print(f"{path}: {'complete' if report['complete'] else 'INCOMPLETE (cut off; read up to the tear)'}")
    print(f"CA: {report['ca']}")
    print(f"verdicts: {report['verdicts']} ({report['approvals']} approvals), {report['signatures_valid']} with a valid "
          f"signature; candidates: {report['candidates']}" +
          (f"; {report['undecodable']} messages did not decode" if report["undecodable"] else ""))
    for p in report["plays"]:
        head = f"plan {p['name']!r} ({p['digest'][:12]}):"
        mark = "ok" if p["ok"] else "NOT PROVEN"
        print(f"  {head} {mark}\n    approval: {p['verdict']}\n    played:   {p['played']}")
    if report["mirror_statuses"]:
        print("  mirror mode: the drives followed the twin's live poses (tsc/twin/joints), which no plan approval "
              "gates: not judged here")
    bad = [p for p in report["plays"] if not p["ok"]]
    if not report["plays"]:
        print("no plan played")
    elif bad:
        print(f"{len(bad)} of {len(report['plays'])} played plans NOT proven approved: "
              + ", ".join(f"{p['name']!r} ({p['digest'][:12]})" for p in bad))
    else:
        print(f"every played plan was approved ({len(report['plays'])}), and played as approved")
    return 1 if bad else 0


def add_parser(sub, parents) -> None:
    p = sub.add_parser("verify", parents=parents, help="prove from a recording that every played plan was approved",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--ca", metavar="FILE", help="the deployment's CA certificate (default --tls DIR's ca.pem, else the "
                                                "one recorded in the file)")
    p.add_argument("--robot", help="the robot config the actuator ran (its --robot; default the default config)")
    p.add_argument("--json", action="store_true", help="the report as one JSON object")
    p.set_defaults(func=cmd_verify)
