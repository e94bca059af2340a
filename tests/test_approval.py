"""The actuator's plan gate (services/actuator/approval.py): each rule of ApprovalMatcher, with real
protobuf candidates and verdicts, their real digests, and a clock the test moves.

Every refusal is checked by its exact reason, since that line is what a person at the actuator reads.
"""
from __future__ import annotations

from schemas.gen import tsc_pb2 as tsc
from services.actuator.approval import CLOCK_SKEW_S, ApprovalMatcher
from twin.plan_check import plan_digest

ROBOT = "BHR-6 arms"          # the matcher compares names only: any config name will do
OTHER = "BHR-6 arms, another lab"
# The documented bound, written out rather than read from approval.KEEP: a test that read it would
# follow any change to it, and "more than 64 plans waiting" is what the actuator's reason promises.
KEEP = 64
T0 = 1_800_000_000 * 10**9    # the test's wall clock, ns
S = 10**9


class Clock:
    """An injected time.time_ns: the matcher sees only what the test sets."""

    def __init__(self, ns: int = T0):
        self.ns = ns

    def __call__(self) -> int:
        return self.ns


def plan(name: str = "wave", last: float = 0.1) -> tsc.Trajectory:
    traj = tsc.Trajectory(name=name, joint_names=["l_shoulder_pitch"])
    traj.points.add(t_s=0.0, positions_rad=[0.0])
    traj.points.add(t_s=1.0, positions_rad=[last])
    return traj


def verdict(traj: tsc.Trajectory, issued_ns: int = T0, robot: str = ROBOT, approved: bool = True,
            reasons: tuple[str, ...] = (), valid_for_s: float = 30.0) -> tsc.PlanVerdict:
    return tsc.PlanVerdict(plan_name=traj.name, plan_sha256=plan_digest(traj), approved=approved,
                           reasons=list(reasons), issued_unix_ns=issued_ns, valid_for_s=valid_for_s, robot=robot)


def matcher(clock: Clock, **kw) -> ApprovalMatcher:
    return ApprovalMatcher(robot=ROBOT, clock=clock, **kw)


def meet(m: ApprovalMatcher, traj: tsc.Trajectory, v: tsc.PlanVerdict, verdict_first: bool = False) -> str:
    """The one decision a candidate and its verdict make, in the given order: its refusal ('' plays)."""
    if verdict_first:
        assert m.verdict(v) == []
        decisions = m.candidate(traj, m.clock())
    else:
        assert m.candidate(traj, m.clock()) == []
        decisions = m.verdict(v)
    [d] = decisions
    assert d.traj is traj and d.digest == plan_digest(traj)
    return d.refused


def stale(age_s: int, limit_s: int) -> str:
    return (f"plan wave: the twin's approval is {age_s} s old, valid for {limit_s} s; "
            "send the plan again to have it verified")


def test_a_fresh_approval_plays_its_candidate_whichever_arrives_first():
    """Verdict and candidate have no order between them: an approval that came before its candidate
    is kept and meets it, as one that came after does."""
    for verdict_first in (False, True):
        m = matcher(Clock())
        assert meet(m, plan(), verdict(plan()), verdict_first) == ""
        assert m.waiting == 0


def test_an_approval_older_than_its_valid_for_s_is_refused():
    """valid_for_s bounds the approval's age, measured when the two meet (in either order): 29 s old
    plays, 31 s old is refused saying how old it is."""
    for verdict_first in (False, True):
        clock = Clock(T0 + 29 * S)
        assert meet(matcher(clock), plan(), verdict(plan(), valid_for_s=30.0), verdict_first) == ""
        clock.ns = T0 + 31 * S
        assert meet(matcher(clock), plan(), verdict(plan(), valid_for_s=30.0), verdict_first) == stale(31, 30)


def test_max_age_s_caps_an_approval_that_claims_longer_or_no_validity():
    """The actuator's max_age_s caps what the verdict claims: valid_for_s 600 (or unset, 0) is held
    to 60 s, so a recording's approval replayed a minute later is refused."""
    for claimed in (600.0, 0.0):
        clock = Clock(T0 + 59 * S)
        assert meet(matcher(clock, max_age_s=60.0), plan(), verdict(plan(), valid_for_s=claimed)) == ""
        clock.ns = T0 + 61 * S
        assert meet(matcher(clock, max_age_s=60.0), plan(), verdict(plan(), valid_for_s=claimed)) == stale(61, 60)


def test_an_approval_from_the_future_plays_within_the_clock_skew_and_not_beyond():
    """Hosts' clocks differ by up to CLOCK_SKEW_S: an approval issued that far ahead of the actuator's
    clock is believed; one from further ahead is refused (no clock of ours issued it)."""
    within, beyond = int(CLOCK_SKEW_S * 0.9 * S), (int(CLOCK_SKEW_S) + 1) * S   # 4.5 s and 6 s ahead
    assert meet(matcher(Clock()), plan(), verdict(plan(), issued_ns=T0 + within)) == ""
    assert meet(matcher(Clock()), plan(), verdict(plan(), issued_ns=T0 + beyond)) == (
        f"plan wave: the twin's approval was issued {beyond // S} s ahead of this actuator's clock (at most "
        f"{CLOCK_SKEW_S:g} s believed); check the hosts' clocks")


def test_an_approval_whose_clocks_cannot_be_compared_is_refused_with_the_reason():
    """Across hosts the twin's issue time is believed only as far as both clocks are measured
    (services/clock.py): while they are not, a fresh approval is refused saying why, and plays once
    they are."""
    why = ["sim's clock on trainer is unmeasured (no answer from the reference)"]
    assert meet(matcher(Clock(), clock_why=lambda: why[0]), plan(), verdict(plan())) == (
        f"plan wave: the twin's approval cannot be aged: {why[0]}")
    why[0] = ""
    assert meet(matcher(Clock(), clock_why=lambda: why[0]), plan(), verdict(plan())) == ""


def test_an_approval_with_a_nan_validity_is_refused():
    """NaN compares false with everything: a validity of NaN must not switch the age check off."""
    old = verdict(plan(), issued_ns=T0 - 3600 * S)
    old.valid_for_s = float("nan")
    assert meet(matcher(Clock()), plan(), old) == "plan wave: the twin's approval has no valid validity (nan s)"


def test_a_candidate_without_a_verdict_is_refused_after_wait_s_and_not_before():
    """expire() refuses a candidate only once it has waited longer than wait_s; the refusal names its
    digest; a verdict that comes after that finds nothing to approve."""
    clock = Clock()
    m = matcher(clock, wait_s=10.0)
    assert m.candidate(plan(), T0) == []
    clock.ns = T0 + 10 * S              # exactly wait_s: still waiting
    assert m.expire() == [] and m.waiting == 1
    clock.ns += 1
    [d] = m.expire()
    assert d.refused == (f"plan wave: no verdict from the twin within 10 s (digest {plan_digest(plan())[:12]}; "
                         "is the sim running its plan check?)")
    assert m.waiting == 0 and m.expire() == []
    assert m.verdict(verdict(plan())) == []


def test_more_than_64_waiting_candidates_refuse_the_oldest():
    """At most KEEP candidates wait: each one beyond refuses the oldest waiting (saying why), whose
    late verdict then plays nothing; the ones still waiting meet theirs."""
    m = matcher(Clock())
    plans = [plan(f"p{k}") for k in range(KEEP + 2)]
    refused = [d for p in plans for d in m.candidate(p, T0)]
    assert [(d.traj.name, d.refused) for d in refused] == [
        (f"p{k}", f"plan p{k}: more than 64 plans waiting for the twin") for k in (0, 1)]
    assert m.waiting == KEEP
    assert m.verdict(verdict(plans[1])) == []
    [d] = m.verdict(verdict(plans[2]))
    assert d.traj is plans[2] and d.refused == ""


def test_more_than_64_verdicts_forget_the_oldest():
    """At most KEEP verdicts are kept: the oldest is forgotten, so its candidate, coming late, waits
    and expires; the next oldest is still there and plays its candidate at once."""
    clock = Clock()
    m = matcher(clock, wait_s=10.0)
    plans = [plan(f"p{k}") for k in range(KEEP + 1)]
    for p in plans:
        assert m.verdict(verdict(p)) == []
    assert m.candidate(plans[0], T0) == [] and m.waiting == 1
    [d] = m.candidate(plans[1], T0)
    assert d.traj is plans[1] and d.refused == ""
    clock.ns = T0 + 11 * S
    [d] = m.expire()
    assert d.traj is plans[0] and "no verdict from the twin within 10 s" in d.refused


def test_a_verdict_for_another_robot_config_is_refused_naming_both():
    """An approval or a rejection judged against another robot config's limits says nothing about
    these drives: refused naming both configs, before its own reasons."""
    for approved in (True, False):
        v = verdict(plan(), robot=OTHER, approved=approved, reasons=() if approved else ("joint_limits: too far",))
        said = "approved" if approved else "rejected"
        assert meet(matcher(Clock()), plan(), v) == (
            f"plan wave: the twin {said} it for robot config {OTHER!r}, this actuator drives {ROBOT!r}; "
            "give the sim and the actuator the same --robot")


def test_a_rejected_verdict_is_refused_with_every_reason_the_twin_gave():
    """A rejection is refused with the twin's reasons joined, or says none were given; a fresh
    rejection is refused for what it says, not for its age."""
    v = verdict(plan(), approved=False, reasons=("joint_limits: l_shoulder_pitch 3.2 rad", "wheel: 4 deg short"))
    assert meet(matcher(Clock()), plan(), v) == ("plan wave: rejected by the twin: joint_limits: l_shoulder_pitch "
                                                 "3.2 rad; wheel: 4 deg short")
    assert meet(matcher(Clock()), plan(), verdict(plan(), approved=False)) == (
        "plan wave: rejected by the twin: no reason given")


def test_an_approval_does_not_approve_a_plan_altered_by_one_point():
    """The approval names a digest: a copy with one position changed is another plan, which the
    approval never meets (before or after it), so the copy waits and expires."""
    clock = Clock()
    m = matcher(clock, wait_s=10.0)
    approved, altered = plan(last=0.1), plan(last=0.1000001)
    assert m.verdict(verdict(approved)) == []
    assert m.candidate(altered, T0) == []
    assert m.verdict(verdict(approved)) == []    # again, after the altered one
    clock.ns = T0 + 11 * S
    [d] = m.expire()
    assert d.traj is altered and "no verdict from the twin" in d.refused


def test_without_the_twin_every_candidate_plays_at_once():
    """required=False (--no-twin): a candidate plays as it arrives, nothing waits, and a verdict
    (a rejection even) changes nothing."""
    m = matcher(Clock(), required=False)
    assert m.label == "off (--no-twin)"
    [d] = m.candidate(plan(), T0)
    assert d.refused == "" and d.digest == plan_digest(plan()) and m.waiting == 0
    assert m.verdict(verdict(plan(), approved=False, reasons=("joint_limits",))) == []
