"""Time across hosts (services/clock.py): the four-timestamp exchange, real processes under a shifted
clock measuring themselves against a reference over real Zenoh sessions on loopback, and the access
control on tsc/clock/sync and tsc/clock/offset/<name> under TLS.

A process's wall clock is shifted with libfaketime (the pinned wheel's bundled library, preloaded,
the monotonic clock left alone), so "another host's clock" is a real process with a real offset.
The reference is served from the test's own process (`bus.serve(CLOCK_SYNC, clock.answer)`, what the
conductor does) without `become_reference`, and every in-process measurement uses a Clock of its own:
the process-wide clock.CLOCK of pytest's process stays "one host".
"""
from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from conftest import ROOT, faketime_env, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock, security
from services.bus import Bus, free_port, make_config

# Beside another test (make test's parallel phase, tests/conftest.py): a fresh port each, and margins
# well over what a loaded machine measured (errors of hundredths of a ms against 2 ms): 11 of 11 at load 8-9.
pytestmark = pytest.mark.parallel

MS = 1_000_000


def clock_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.launch.clock", *args]


def proc_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != clock.ENV_SYNC}
    return dict(env, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", **extra)


@contextlib.contextmanager
def reference(port: int):
    """The reference clock in this process, as the conductor serves it; yields (bus, answered list)."""
    answered: list[int] = []

    def answer(req: tsc.ClockSyncRequest) -> tsc.ClockSyncReply:
        answered.append(req.t1_ns)
        return clock.answer(req)

    with Bus.open("launch", make_config(port=port)) as bus:
        bus.serve(topics.CLOCK_SYNC, answer)
        yield bus, answered


# ---- the equations ------------------------------------------------------------------------

def test_the_exchange_equations_on_known_numbers():
    # The reference runs 500 ns ahead; 100 ns each way; it takes 100 ns to answer.
    # t1 = 1000 (ours), t2 = 1000 + 100 + 500 = 1600, t3 = 1700 (its), t4 = 1000 + 300 = 1300 (ours).
    offset, rtt = clock.exchange(1000, tsc.ClockSyncReply(t1_ns=1000, t2_ns=1600, t3_ns=1700), 1300)
    assert (offset, rtt) == (500, 200)
    # The reference 2 s behind, symmetric 1 ms ways, 0.5 ms inside: the sign says who is ahead.
    t1 = 10 * 10**9
    r = tsc.ClockSyncReply(t2_ns=t1 + MS - 2 * 10**9, t3_ns=t1 + MS + MS // 2 - 2 * 10**9)
    assert clock.exchange(t1, r, t1 + 2 * MS + MS // 2) == (-2 * 10**9, 2 * MS)
    # Asymmetric ways (900 there, 100 back, no true offset): the estimate is off by the asymmetry's
    # half, within the half round trip that the uncertainty states.
    offset, rtt = clock.exchange(0, tsc.ClockSyncReply(t2_ns=900, t3_ns=900), 1000)
    assert (offset, rtt) == (400, 1000) and abs(offset) <= rtt / 2
    e = clock.Estimate(offset_ns=400, rtt_ns=1000, at_mono=100.0, reference="launch@x")
    # half the round trip, plus DRIFT_PPM for each second since: 100 ppm of 10 s is 1 ms
    assert e.uncertainty_ns(100.0) == 500 and e.uncertainty_ns(110.0) == 500 + MS


def test_sync_is_wanted_off_loopback_or_when_asked(monkeypatch):
    monkeypatch.delenv(clock.ENV_SYNC, raising=False)
    assert not clock.sync_wanted(["tcp/127.0.0.1:7447", "tcp/127.0.0.1:0", "tls/localhost:7447", "tcp/[::1]:7447"])
    assert clock.sync_wanted(["tcp/127.0.0.1:7447", "tls/10.0.0.2:7447"])
    monkeypatch.setenv(clock.ENV_SYNC, "on")
    assert clock.sync_wanted(["tcp/127.0.0.1:7447"])
    monkeypatch.setenv(clock.ENV_SYNC, "off")
    assert not clock.sync_wanted(["tls/10.0.0.2:7447"])


def test_a_sessions_endpoints_are_those_it_reaches_others_by():
    """A client (of a router, say) listens on nothing, whatever zenoh's per-mode defaults list: only
    its connect endpoints say whether it leaves this host. A peer's listen endpoints count too."""
    from services.bus import _endpoints, make_config
    assert _endpoints(make_config(7447)) == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:0", "tcp/127.0.0.1:7447"]
    client = zenoh.Config()
    client.insert_json5("mode", '"client"')
    client.insert_json5("connect/endpoints", '["tls/127.0.0.1:7448"]')
    assert _endpoints(client) == ["tls/127.0.0.1:7448"]
    assert _endpoints(zenoh.Config()) == ["tcp/[::]:0"]   # a default peer listens on every interface


# ---- a shifted process measures its shift ------------------------------------------------

@pytest.mark.parametrize("shift, ns", [("+0.2", 200 * MS), ("-0.2", -200 * MS), ("+10", 10_000 * MS)])
def test_a_shifted_process_measures_its_shift_and_stamps_in_bus_time(shift, ns, zenoh_port, tmp_path):
    """`python -m services.launch.clock measure` under a clock `shift` off ours, against our reference:
    its published offset is minus the shift within a couple of ms, with state "measured", the reference
    named, and an uncertainty that covers the error; the bus stamps it sends in are our clock, not its own."""
    got: list[tuple[tsc.ClockOffset, int, int]] = []   # (status, its stamp, our wall clock on arrival)
    with reference(zenoh_port) as (ref, answered):
        ref.subscribe(topics.clock_key("shifted"), lambda m, meta: got.append((m, meta.stamp_ns, time.time_ns())))
        p = subprocess.run(clock_cmd("measure", "--count", "2", "--identity", "shifted",
                                     "--zenoh-port", str(zenoh_port)),
                           cwd=ROOT, env=proc_env(**faketime_env(shift)), capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stdout + p.stderr
        wait_until(lambda: got, 10, "tsc/clock/offset/shifted")
    lines = [line for line in p.stdout.splitlines() if line.startswith("clock: ")]
    assert len(lines) == 2 and all(("ahead of launch@" if ns > 0 else "behind launch@") in line for line in lines), \
        p.stdout
    msg, stamp, arrived = got[-1]
    assert msg.state == "measured" and msg.service == "shifted" and msg.reference == f"launch@{clock.host_name()}"
    err = msg.offset_ns + ns        # the reference's clock minus its own is minus the shift
    assert abs(err) < 2 * MS, (msg, err)
    assert abs(err) <= msg.uncertainty_ns + 0.5 * MS and 0 < msg.uncertainty_ns < 2 * MS, msg
    assert msg.rtt_ns > 0 and msg.exchanges == clock.BURST and msg.bursts >= 1 and msg.unanswered == 0, msg
    assert len(answered) >= clock.BURST
    # Its stamps are bus time: our clock within the trip here and the correction's error, not `shift` off.
    assert abs(stamp - arrived) < 50 * MS, (stamp - arrived) / MS
    assert abs(msg.measured_ns - arrived) < (clock.PERIOD_S + 1) * 1e9, (msg.measured_ns - arrived) / MS


def test_a_burst_keeps_its_least_queued_exchange_and_counts_what_went_unanswered(zenoh_port):
    """One burst against a reference that holds every other request 30 ms before it reads t2 (a queue on
    the way there: the offset of such an exchange is 15 ms off, its round trip 30 ms longer), and answers
    one with another request's t1 (a late reply): the burst keeps a quick exchange, within 2 ms, and
    counts the late one unanswered."""
    n = [0]

    def queued(req: tsc.ClockSyncRequest) -> tsc.ClockSyncReply:
        n[0] += 1
        if n[0] == 3:
            return clock.answer(tsc.ClockSyncRequest(t1_ns=req.t1_ns - 1))
        if n[0] % 2 == 0:
            time.sleep(0.03)
        return clock.answer(req)

    own = clock.Clock()
    with Bus.open("launch", make_config(port=zenoh_port)) as ref, Bus.open("viewer", make_config(port=zenoh_port)) as bus:
        ref.serve(topics.CLOCK_SYNC, queued)
        sync = clock.ClockSync(bus, clock=own)
        try:
            wait_until(lambda: sync._querier.matching_status.matching, 20, "the reference's queryable")
            best = sync.measure_once()
        finally:
            sync.close()
    assert n[0] == clock.BURST and own.exchanges == clock.BURST - 1 and own.unanswered == 1
    assert best is own.estimate and own.state == "measured" and own.bursts == 1
    assert best.rtt_ns < 10 * MS and abs(best.offset_ns) < 2 * MS, best


def test_a_clock_goes_unmeasured_when_the_reference_is_gone(zenoh_port, monkeypatch):
    """A ClockSync of its own (period 0.1 s) measures against the reference; the reference goes away and
    after STALE_S the clock says unmeasured: no uncertainty, its status "unmeasured", each exchange unanswered."""
    monkeypatch.setattr(clock, "STALE_S", 1.0)
    own = clock.Clock()
    own.state = "unmeasured"
    statuses: list[tsc.ClockOffset] = []
    with Bus.open("viewer", make_config(port=zenoh_port)) as bus:
        bus.subscribe(topics.clock_key("viewer"), lambda m, meta: statuses.append(m))
        sync = clock.ClockSync(bus, clock=own, period_s=0.1)
        try:
            with reference(zenoh_port) as (_, answered):
                sync.start()
                wait_until(lambda: own.state == "measured" and own.bursts >= 2, 20, "two bursts measured")
                assert own.uncertainty_ns() is not None and own.uncertainty_ns() < 2 * MS
                assert abs(own.offset_ns) < 2 * MS            # one clock: the same wall clock both sides
                wait_until(lambda: any(s.state == "measured" for s in statuses), 10, "a measured status")
                assert "behind" in own.describe() or "ahead of" in own.describe()
            gone_at, unanswered = time.monotonic(), own.unanswered
            wait_until(lambda: own.uncertainty_ns() is None, 10, "unmeasured once the reference is gone")
            assert time.monotonic() - gone_at >= clock.STALE_S - 2 * 0.1 - clock.BURST * 0.05
            assert own.status("viewer").state == "unmeasured"
            assert "unmeasured (no answer from the reference for" in own.describe()
            n = len(statuses)
            wait_until(lambda: len(statuses) > n and statuses[-1].state == "unmeasured", 10, "an unmeasured status")
            assert own.unanswered > unanswered
        finally:
            sync.close()


def test_one_host_measures_nothing_and_bus_time_is_the_wall_clock(zenoh_port, tmp_path):
    """A service on loopback, no TSC_CLOCK_SYNC, with a reference there to ask: it never asks, publishes
    no offset, and its stamps are its own wall clock, shifted or not (one host has one clock)."""
    offsets: list[str] = []
    stamps: list[tuple[int, int]] = []
    script = ("import logging, time\n"
              "from services import clock\n"
              "from services.bus import Bus, make_config\n"
              f"with Bus.open('viewer', make_config(port={zenoh_port})) as bus:\n"
              "    assert bus.clock_sync is None and not bus.across_hosts, 'measuring on one host'\n"
              "    for _ in range(10):\n"
              "        bus.log(logging.INFO, 'hello')\n"
              "        time.sleep(0.3)\n"
              "    print('state', clock.CLOCK.state, clock.CLOCK.offset_ns, clock.now_ns() - time.time_ns() < 10**6)\n")
    with reference(zenoh_port) as (ref, answered):
        ref.subscribe(topics.CLOCK, lambda m, meta: offsets.append(meta.key))
        ref.subscribe(topics.log_key("viewer"), lambda m, meta: stamps.append((meta.stamp_ns, time.time_ns())))
        p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=proc_env(**faketime_env("+0.2")),
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stdout + p.stderr
        wait_until(lambda: len(stamps) >= 5, 10, "the service's log lines")
    assert "state one host 0 True" in p.stdout, p.stdout
    assert answered == [] and offsets == []
    # 3 s of a service: a burst would have come at once, and one every PERIOD_S. Its stamps are its own
    # clock, 200 ms ahead of ours, uncorrected: on one host no check compares them with another's.
    # (its way here, late on a loaded machine, shortens the difference: 100 ms still tells 200 from 0)
    assert all(100 * MS < stamp - arrived < 300 * MS for stamp, arrived in stamps), \
        [(s - a) / MS for s, a in stamps]
    # and in this process too: nothing measured, bus time is the wall clock
    assert clock.CLOCK.state == "one host" and clock.CLOCK.offset_ns == 0
    assert abs(clock.now_ns() - time.time_ns()) < MS


def test_a_malformed_request_gets_an_error_and_the_reference_keeps_answering(zenoh_port):
    with reference(zenoh_port) as (ref, answered), Bus.open("viewer", make_config(port=zenoh_port)) as asker:
        good = tsc.ClockSyncRequest(t1_ns=time.time_ns())
        first = asker.call_until(topics.CLOCK_SYNC, good, timeout=20)
        assert first.t1_ns == good.t1_ns and first.t2_ns <= first.t3_ns
        for bad in (b"\xff\xff\xff", b"\x0a\xff", b"\x08"):
            # One reply, and the query ends with it (Bus.serve drops it): not held open by the logged
            # rejection's traceback until zenoh's own "Timeout" reply, 5 s on.
            t = time.monotonic()
            [reply] = list(asker.session.get(topics.CLOCK_SYNC, payload=bad, timeout=5.0))
            assert time.monotonic() - t < 2.0
            assert reply.ok is None, reply
            why = reply.err.payload.to_bytes().decode()
            assert why.startswith("request does not decode as tsc.ClockSyncRequest"), why
        assert ref.rejected[topics.CLOCK_SYNC] == 3
        again = tsc.ClockSyncRequest(t1_ns=time.time_ns())
        reply = asker.call(topics.CLOCK_SYNC, again, timeout=5.0)
        assert reply.t1_ns == again.t1_ns and reply.host == clock.host_name()
        assert answered == [good.t1_ns, again.t1_ns]


# ---- whom a check may believe --------------------------------------------------------------

def offset_msg(service: str, state: str = "measured", uncertainty_ms: float = 0.5) -> tsc.ClockOffset:
    return tsc.ClockOffset(service=service, host=f"{service}-pc", state=state, offset_ns=-200 * MS,
                           uncertainty_ns=int(uncertainty_ms * MS))


def test_the_clock_book_says_whom_a_check_may_believe(monkeypatch):
    own = clock.Clock()
    monkeypatch.setattr(clock, "CLOCK", own)
    book = clock.ClockBook()
    assert book.why_not("sim", 5 * MS) == ""       # one host: nothing to measure, every stamp comparable
    own.state = "unmeasured"
    assert book.why_not("sim", 5 * MS).startswith("this host's clock is unmeasured (no answer from")
    own.update(clock.Estimate(offset_ns=3 * MS, rtt_ns=2 * MS, at_mono=time.monotonic(), reference="launch@h"), 8)
    assert own.state == "measured" and own.offset_ns == 3 * MS
    assert book.why_not("sim", 5 * MS) == "sim's clock is unmeasured (no tsc/clock/offset/sim for 10 s)"
    book.see(offset_msg("sim", state="unmeasured"))
    assert book.why_not("sim", 5 * MS) == "sim's clock on sim-pc is unmeasured (no answer from the reference)"
    book.see(offset_msg("sim", uncertainty_ms=3.5))           # 1 ms of ours + 3.5 of its
    why = book.why_not("sim", 4 * MS)
    assert why.startswith("the clocks of this host and sim's (sim-pc) agree only within +- 4.5 ms, more than the 4 ms"), why
    assert book.why_not("sim", 5 * MS) == ""
    book.see(offset_msg("sim", state="reference", uncertainty_ms=0))
    assert book.why_not("sim", 2 * MS) == ""
    # A figure is believed only while fresh: one not heard for STALE_S is unmeasured again.
    monkeypatch.setattr(clock, "STALE_S", 0.2)
    time.sleep(0.3)
    assert own.uncertainty_ns() is None                      # our own, as old, first
    assert book.why_not("sim", 5 * MS).startswith("this host's clock is unmeasured (no answer from "
                                                  "the reference for 0 s")
    own.update(clock.Estimate(offset_ns=3 * MS, rtt_ns=2 * MS, at_mono=time.monotonic(), reference="launch@h"), 8)
    assert book.why_not("sim", 5 * MS) == "sim's clock is unmeasured (no tsc/clock/offset/sim for 0.2 s)"
    assert book.of("sim") is None and book.all() == {}


# ---- access control under TLS --------------------------------------------------------------

def open_as(pki_dir: Path, name: str, port: int) -> Bus:
    return Bus.open(name, make_config(port=port, tls_dir=pki_dir, identity=name))


def test_tls_every_identity_asks_only_launch_answers_and_each_puts_only_its_own_offset(pki):
    """Under the registry's access control: every identity may query tsc/clock/sync and gets one answer,
    the conductor's (`launch`), never an impostor's queryable; each may put its own tsc/clock/offset/<name>,
    and one putting another's key is denied on arrival."""
    port = free_port()
    site = pki / "site"
    impostors = ("sim", "viewer")                  # not the registry's server of tsc/clock/sync
    asked = {name: 0 for name in impostors}

    def fake(name):
        def handler(req):
            asked[name] += 1
            return tsc.ClockSyncReply(t1_ns=req.t1_ns, t2_ns=1, t3_ns=1, host=f"impostor {name}")
        return handler

    seen: list[tuple[str, str]] = []
    with contextlib.ExitStack() as stack:
        ref = stack.enter_context(open_as(site, "launch", port))
        ref.serve(topics.CLOCK_SYNC, clock.answer)
        ref.subscribe(topics.CLOCK, lambda m, meta: seen.append((meta.key, m.host)))
        for name in impostors:
            stack.enter_context(open_as(site, name, port)).serve(topics.CLOCK_SYNC, fake(name))
        wait_until(lambda: set(impostors) <= ref.alive(), 20, "the impostors on the bus")
        for name in security.identities():
            with open_as(site, name, port) as b:
                t1 = time.time_ns()
                first = b.call_until(topics.CLOCK_SYNC, tsc.ClockSyncRequest(t1_ns=t1), timeout=20)
                assert first.host == clock.host_name() and first.t1_ns == t1, (name, first)
                # every reply to one query: the conductor's only
                replies = list(b.session.get(topics.CLOCK_SYNC, payload=tsc.ClockSyncRequest(t1_ns=t1).SerializeToString(),
                                             timeout=2.0))
                hosts = [tsc.ClockSyncReply.FromString(r.ok.payload.to_bytes()).host for r in replies if r.ok]
                assert hosts == [clock.host_name()], (name, hosts)
                if name in topics.FORWARDERS:   # a router forwards everyone's puts: not an impostor test
                    forged = None
                else:
                    victim = "actuator" if name != "actuator" else "sim"
                    forged = b.publisher(topics.clock_key(victim))
                    forged.put(tsc.ClockOffset(service=victim, host=f"forged by {name}"))
                own = b.publisher(topics.clock_key(name))
                assert own.wait_matched(10), name
                own.put(tsc.ClockOffset(service=name, host=f"{name}'s own"))
                # the forgery went first on the same link and subscription: had it passed, it is here by now
                wait_until(lambda: (topics.clock_key(name), f"{name}'s own") in seen, 10, f"{name}'s own offset")
        assert [s for s in seen if s[1].startswith("forged")] == []
        assert {k for k, _ in seen} == {topics.clock_key(n) for n in security.identities()}
    assert asked == {name: 0 for name in impostors}


def test_help():
    r = subprocess.run(clock_cmd("--help"), cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert "{measure,serve}" in r.stdout and "chronyc tracking" in r.stdout, r.stdout
    assert "answer as the reference clock" in r.stdout, r.stdout
    r = subprocess.run(clock_cmd("measure", "--help"), cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0 and "--count" in r.stdout and "--zenoh-port" in r.stdout, r.stdout + r.stderr


def test_the_run_summary_names_each_hosts_clock_and_warns_beyond_a_second():
    """The conductor's summary: per host the largest offset of its processes, the worst of all, and a
    loud word where a host is more than WARN_OFFSET_S off (corrected, but to be synchronised)."""
    from services.launch.conductor import clock_summary
    book = clock.ClockBook()
    book.see(tsc.ClockOffset(service="launch", host="robot", state="reference"))
    book.see(tsc.ClockOffset(service="sim", host="twin", state="measured", offset_ns=-200 * MS, uncertainty_ns=MS // 4))
    book.see(tsc.ClockOffset(service="shelf", host="twin", state="measured", offset_ns=-199 * MS, uncertainty_ns=MS // 4))
    book.see(tsc.ClockOffset(service="learner", host="trainer", state="unmeasured"))
    fields = clock_summary(book)
    assert fields == {"clock_offsets_ms": "trainer unmeasured; twin -200.000 +- 0.250",
                      "clock_offset_max_ms": "200.000 (twin)"}, fields
    book.see(tsc.ClockOffset(service="sim", host="twin", state="measured", offset_ns=10_000 * MS, uncertainty_ns=MS))
    fields = clock_summary(book)
    assert fields["clock_offset_max_ms"] == "10000.000 (twin)"
    assert "twin's clock is 10.0 s off the conductor's" in fields["clock_warning"], fields
    assert clock_summary(clock.ClockBook()) == {}   # one host: nothing measured, nothing said


def test_a_burst_through_a_congested_link_does_not_widen_the_estimate_but_a_stepped_clock_replaces_it():
    """The estimate held, aged by its drift, stays while a looser burst agrees with it (every exchange
    queued: the mirror's tolerance must not fail on it); one that disagrees beyond both uncertainties
    means the clock was stepped, and replaces it."""
    c = clock.Clock()
    now = time.monotonic()
    c.update(clock.Estimate(-200 * MS, MS // 2, now, "launch@robot"), 8)          # +- 0.25 ms
    c.update(clock.Estimate(-203 * MS, 30 * MS, now, "launch@robot"), 8)          # +- 15 ms, agrees
    assert c.offset_ns == -200 * MS and c.uncertainty_ns() < MS and c.bursts == 2
    c.update(clock.Estimate(800 * MS, 30 * MS, now, "launch@robot"), 8)           # 1 s away: stepped
    assert c.offset_ns == 800 * MS and c.uncertainty_ns() >= 15 * MS
    c.update(clock.Estimate(801 * MS, MS // 2, now, "launch@robot"), 8)           # tighter: taken
    assert c.offset_ns == 801 * MS and c.uncertainty_ns() < MS
