"""The actuator's side of the plan gate: a candidate plays only with the twin's approval of its digest.

`ApprovalMatcher` matches each candidate with its verdict:

    candidate (tsc/plan/candidate)   named by twin.plan_check.plan_digest; waits up to `wait_s`
    verdict   (tsc/plan/verdict)     approved, naming that digest and this actuator's robot config,
                                     issued at most valid_for_s ago (and at most `max_age_s`): the
                                     plan goes to the drives; rejected: refused with every reason
                                     the twin gave

A copy of an approved plan changed anywhere has another digest, so no approval. A stale approval
(a recording replayed onto the bus, say) is refused by its issue time. A verdict on another robot
config (a sim started with another --robot) is refused naming both configs: its limits are not
this robot's, so neither its approval nor its reasons say anything about these drives. Verdicts and candidates come
from two publishers with no order between them, so a verdict may arrive first: both are kept by
digest until they meet or expire. `required=False` (`--no-twin`) plays every valid candidate at
once, and the actuator's status, the run summary and the recording say so.

Where the deployment has a CA, a verdict counts only with the twin's signature (services/signing.py):
one unsigned, signed by another identity or altered after signing is refused as it arrives, before it
is kept, so a forgery can neither approve a plan nor displace the twin's own verdict on it. The access
control alone trusts whoever sent a verdict on the last link; the signature holds through routers,
bridges and buses without access control.
"""
from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

from schemas.gen import tsc_pb2 as tsc
from services.signing import CLOCK_SKEW_S, MAX_AGE_S, SignatureError, VerdictVerifier
from twin.plan_check import plan_digest

KEEP = 64             # verdicts and candidates remembered (oldest forgotten first)


@dataclass
class Decision:
    """What to do with one candidate: play it, or refuse it and say why."""
    traj: tsc.Trajectory
    digest: str
    arrival_ns: int
    refused: str = ""     # empty: play it
    verdict_only: bool = False   # a verdict refused at the door: no candidate is decided by it


class ApprovalMatcher:
    """Candidates and verdicts kept by digest until they meet: each meeting (or a wait that ran out) is a Decision."""

    def __init__(self, robot: str, required: bool = True, wait_s: float = 10.0, max_age_s: float = MAX_AGE_S,
                 clock=time.time_ns, verifier: VerdictVerifier | None = None, clock_why=lambda: ""):
        """robot: the name of the robot config these drives run (RobotConfig.name), which a verdict must name.
        verifier: the deployment's CA; with it, only verdicts the twin signed count.
        clock: bus time (services/clock.py), the timebase of the twin's issue time.
        clock_why: '' while the twin's clock and this one are measured within CLOCK_SKEW_S; else why not."""
        self.robot, self.required, self.wait_s, self.max_age_s, self.clock = robot, required, wait_s, max_age_s, clock
        self.clock_why = clock_why
        self.verifier = verifier
        self.verdicts_refused = 0
        self._lock = threading.Lock()
        self._waiting: OrderedDict[str, tuple[tsc.Trajectory, int]] = OrderedDict()
        self._verdicts: OrderedDict[str, tsc.PlanVerdict] = OrderedDict()

    @property
    def label(self) -> str:
        if not self.required:
            return "off (--no-twin)"
        return "twin, signed" if self.verifier is not None else "twin"

    @property
    def waiting(self) -> int:
        with self._lock:
            return len(self._waiting)

    def candidate(self, traj: tsc.Trajectory, arrival_ns: int) -> list[Decision]:
        digest = plan_digest(traj)
        if not self.required:
            return [Decision(traj, digest, arrival_ns)]
        with self._lock:
            verdict = self._verdicts.get(digest)
            if verdict is not None:
                return [self._decide(traj, digest, arrival_ns, verdict)]
            self._waiting[digest] = (traj, arrival_ns)
            self._waiting.move_to_end(digest)
            return [Decision(t, d, a, f"plan {t.name}: more than {KEEP} plans waiting for the twin")
                    for d, (t, a) in self._overflow(self._waiting)]

    def verdict(self, v: tsc.PlanVerdict) -> list[Decision]:
        if self.required and self.verifier is not None:
            try:
                self.verifier.check(v)
            except SignatureError as e:   # said and counted; a candidate waiting for the twin waits on
                self.verdicts_refused += 1
                said = "approving" if v.approved else "rejecting"
                return [Decision(tsc.Trajectory(name=v.plan_name), v.plan_sha256, self.clock(),
                                 f"a verdict {said} plan {v.plan_name!r} ({v.plan_sha256[:12]}): {e}",
                                 verdict_only=True)]
        with self._lock:
            self._verdicts[v.plan_sha256] = v
            self._verdicts.move_to_end(v.plan_sha256)
            self._overflow(self._verdicts)
            waiting = self._waiting.pop(v.plan_sha256, None)
            if waiting is None or not self.required:
                return []
            return [self._decide(waiting[0], v.plan_sha256, waiting[1], v)]

    def expire(self) -> list[Decision]:
        """Candidates that waited longer than wait_s for a verdict: refused."""
        now = self.clock()
        with self._lock:
            late = [(d, t, a) for d, (t, a) in self._waiting.items() if now - a > self.wait_s * 1e9]
            for d, _, _ in late:
                del self._waiting[d]
        return [Decision(t, d, a, f"plan {t.name}: no verdict from the twin within {self.wait_s:g} s "
                                  f"(digest {d[:12]}; is the sim running its plan check?)") for d, t, a in late]

    def _decide(self, traj: tsc.Trajectory, digest: str, arrival_ns: int, v: tsc.PlanVerdict) -> Decision:
        if v.robot != self.robot:   # first: another robot's limits make its reasons no reasons here either
            said = "approved" if v.approved else "rejected"
            return Decision(traj, digest, arrival_ns, f"plan {traj.name}: the twin {said} it for robot config "
                                                      f"{v.robot!r}, this actuator drives {self.robot!r}; "
                                                      "give the sim and the actuator the same --robot")
        if not v.approved:
            why = "; ".join(v.reasons) or "no reason given"
            return Decision(traj, digest, arrival_ns, f"plan {traj.name}: rejected by the twin: {why}")
        age = (self.clock() - v.issued_unix_ns) / 1e9
        if not math.isfinite(v.valid_for_s) or v.valid_for_s < 0:   # NaN would pass every comparison below
            return Decision(traj, digest, arrival_ns, f"plan {traj.name}: the twin's approval has no valid "
                                                      f"validity ({v.valid_for_s!r} s)")
        limit = min(v.valid_for_s or self.max_age_s, self.max_age_s)
        why = self.clock_why()
        if why:   # across hosts: an issue time from an unmeasured clock says nothing about the approval's age
            return Decision(traj, digest, arrival_ns, f"plan {traj.name}: the twin's approval cannot be aged: {why}")
        if age < -CLOCK_SKEW_S:
            return Decision(traj, digest, arrival_ns, f"plan {traj.name}: the twin's approval was issued {-age:.0f} s "
                                                      f"ahead of this actuator's clock (at most {CLOCK_SKEW_S:g} s "
                                                      "believed); check the hosts' clocks")
        if age > limit:
            return Decision(traj, digest, arrival_ns, f"plan {traj.name}: the twin's approval is {age:.0f} s old, "
                                                      f"valid for {limit:g} s; send the plan again to have it verified")
        return Decision(traj, digest, arrival_ns)

    @staticmethod
    def _overflow(d: OrderedDict) -> list:
        out = []
        while len(d) > KEEP:
            out.append(d.popitem(last=False))
        return out
