"""The twin as the gate: how fast it verifies, what the gate adds before the drives move, and how
fast a mirrored pose reaches them.

    python -m bench gate [--quick]

1. Verification of `make up`'s plan (the demonstration stretched to 25 s, 201 points at 0.125 s)
   against its duration (target: under 0.5 s, at least 50x faster than real time), and against
   the bare servoed playback of the same plan in the same process (what the checks cost on top).
2. Signed approvals (services/signing.py): the twin's signature on that plan's verdict and the
   actuator's check of it, per plan, against the verification in the same process (the gate's
   whole budget is 0.5 s). And the audit's CPU while it watches the 200 Hz mirror stream for
   forgeries, against its idle CPU.
3. Candidate on the bus -> its first set-point on CAN (the actuator's plan_to_first_setpoint_ms),
   with the gate (sim + actuator), with the gate and signed verdicts (sim --signing-dir, actuator
   --approval-ca), and without it (actuator --no-twin), the same 25 s plan, same run. (Take end ->
   first set-point adds the training before it: `make up`'s summary.)
4. Mirror latency: `services.launch mirror` (emulated shelf playing the demonstration, sim,
   actuator, recorder) recorded, then bench.mirror_latency: shelf -> twin, -> drive command,
   -> drive actual by cross-correlation of the joint that moves most (target: command <= 15 ms).
"""
from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.mirror_latency import mirror_latency
from bench.processes import spawn, stop, wait_line
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.actuator.mirror import FOLLOWER_ENV as MIRROR_FOLLOWER_ENV
from services.bus import Bus, free_port, make_config
from twin import robot_config
from twin.bhr import BHRConfig
from twin.demo import load_csv
from twin.plan_verifier import PlanVerifier
from twin.robot import BHR_JOINTS
from twin.task import load_task

ROOT = Path(__file__).resolve().parent.parent


def up_plan(points: int = 201, period_s: float = 0.125) -> tsc.Trajectory:
    task = load_task("steer_left_30")
    q = load_csv(task.demo_path("csv")).resample(points)
    tr = tsc.Trajectory(name="bench", source="bench", joint_names=list(BHR_JOINTS), period_s=period_s)
    for k, row in enumerate(q):
        tr.points.add(t_s=k * period_s, positions_rad=row.tolist())
    return tr


def verification(repeats: int) -> dict:
    verifier = PlanVerifier(robot_config.load(), load_task("steer_left_30"), BHRConfig())
    plan = up_plan()
    t = np.array([p.t_s for p in plan.points])
    q = np.array([list(p.positions_rad) for p in plan.points])
    w = verifier.world

    def bare():
        w.reset()
        w.set_joints_kinematic(q[0])
        for k in range(1, len(t)):
            w.step_servo(q[k], max(1, round((t[k] - t[k - 1]) / w.model.opt.timestep)))

    verify_s, bare_s = [], []
    for _ in range(repeats):   # alternated, so a change of load hits both
        t0 = time.perf_counter()
        v = verifier.verify(plan).verdict
        verify_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        bare()
        bare_s.append(time.perf_counter() - t0)
    assert v.approved, list(v.reasons)
    med, bare_med = float(np.median(verify_s)), float(np.median(bare_s))
    return {"plan_duration_s": float(t[-1]), "verify_s_median": med, "verify_s_max": float(np.max(verify_s)),
            "x_real_time": float(t[-1] / med), "bare_playback_s_median": bare_med,
            "verify_over_bare": med / bare_med}


def signing(repeats: int, verify_s: float) -> dict:
    """Sign make up's verdict and check it, as the sim and the actuator do, per plan: the first check
    by a fresh verifier (its certificate checked against the CA too) and the cached ones after."""
    from services import security
    from services.signing import VerdictSigner, VerdictVerifier

    verdict = PlanVerifier(robot_config.load(), load_task("steer_left_30"), BHRConfig()).verify(up_plan()).verdict
    with tempfile.TemporaryDirectory() as tmp:
        security.make_certs(Path(tmp), ["sim"])
        signer = VerdictSigner.from_dir(Path(tmp))
        ca = Path(tmp) / "ca.pem"
        sign_s, cold_s, warm_s = [], [], []
        warm = VerdictVerifier.from_file(ca)
        for _ in range(max(repeats, 20)):
            t0 = time.perf_counter()
            signer.sign(verdict)
            t1 = time.perf_counter()
            VerdictVerifier.from_file(ca).check(verdict)
            t2 = time.perf_counter()
            warm.check(verdict)
            t3 = time.perf_counter()
            sign_s.append(t1 - t0)
            cold_s.append(t2 - t1)
            warm_s.append(t3 - t2)
    med = {k: float(np.median(v)) * 1000 for k, v in (("sign", sign_s), ("cold", cold_s), ("warm", warm_s))}
    return {"verdict_bytes": verdict.ByteSize(), "sign_ms_median": med["sign"], "check_first_ms_median": med["cold"],
            "check_ms_median": med["warm"], "share_of_verification": (med["sign"] + med["cold"]) / (verify_s * 1000),
            "gate_total_ms": verify_s * 1000 + med["sign"] + med["cold"]}


def audit_watch(seconds: float) -> dict:
    """The audit's CPU (a real process, TLS and the rules) idle, and while the sim's 200 Hz mirror stream
    (tsc/twin/joints, which it watches for forgeries) passes, alternated twice in one run."""
    import psutil
    from foxglove_schemas_protobuf.JointState_pb2 import JointState
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

    from services import security

    with tempfile.TemporaryDirectory() as tmp:
        certs, port = Path(tmp), free_port()
        security.make_certs(certs, ["audit", "sim", "actuator"])
        audit = spawn(["-m", "services.audit", "--tls", str(certs)], port)
        shares: dict[str, list[float]] = {"idle": [], "mirror_200hz": []}
        try:
            wait_line(audit, "audit: watching")
            proc = psutil.Process(audit.pid)

            def joined(name: str) -> Bus:
                return Bus.open(name, make_config(port=port, tls_dir=certs, identity=name))
            with joined("actuator") as act, joined("sim") as sim:
                act.subscribe(topics.TWIN_JOINTS, lambda m, meta: None)
                pub = sim.publisher(topics.TWIN_JOINTS)
                pub.wait_matched(20)
                pose = JointStates(joints=[JointState(name=n, position=0.1) for n in BHR_JOINTS])
                for label in ("idle", "mirror_200hz") * 2:
                    c0, t0 = proc.cpu_times(), time.monotonic()
                    while time.monotonic() - t0 < seconds:
                        if label == "idle":
                            time.sleep(0.05)
                        else:
                            pub.put(pose)
                            time.sleep(0.005)
                    c1 = proc.cpu_times()
                    shares[label].append((c1.user + c1.system - c0.user - c0.system) / (time.monotonic() - t0))
        finally:
            stop(audit, sig=signal.SIGINT)
    return {"idle_core_share": float(np.median(shares["idle"])),
            "mirror_200hz_core_share": float(np.median(shares["mirror_200hz"]))}


RESEND_S = 5.0     # a candidate not started by then is sent again (see first_setpoint)


def first_setpoint(repeats: int) -> dict:
    """plan_to_first_setpoint_ms with the twin, with the twin's verdicts signed, and without the twin."""
    from services import security

    out = {}
    resends = 0
    certs = Path(tempfile.mkdtemp(prefix="bench-gate-certs-"))
    security.make_certs(certs, ["sim"])
    try:
        for label, with_twin, signed in (("gate", True, False), ("gate_signed", True, True), ("no_twin", False, False)):
            port = free_port()
            act_args = ["--no-twin"] if not with_twin else ["--approval-ca", str(certs / "ca.pem")] if signed else []
            procs = [spawn(["-m", "services.actuator", *act_args], port),
                     spawn(["-m", "emulators.drives"], port)]   # the drives, a process of their own
            if with_twin:
                procs.append(spawn(["-m", "services.sim", "--no-mirror", *(["--signing-dir", str(certs)] if signed else [])],
                                   port))
            try:
                wait_line(procs[0], "actuator: drives operation enabled")
                if with_twin:
                    wait_line(procs[2], "sim: ready")
                with Bus.open("bench-gate", make_config(port=port)) as bus:
                    statuses: list = []
                    bus.subscribe(topics.ACTUATOR_STATUS, lambda m, _: statuses.append(m))
                    pub = bus.publisher(topics.PLAN_CANDIDATE)
                    pub.wait_matched(20)
                    ms = []
                    for k in range(repeats):
                        plan = up_plan()   # make up's 25 s plan; each pre-empts the last once it has started
                        plan.name = f"bench{k}"
                        # wait_matched says one subscriber met us; with the twin there are two (the sim
                        # verifies, the actuator plays), and the other may not have yet. A candidate only
                        # one of them got starts nothing, so it is sent again until the plan starts (the
                        # actuator times its first set-point from the candidate it plays).
                        pub.put(plan)
                        deadline, resend_at = time.monotonic() + 30, time.monotonic() + RESEND_S
                        while time.monotonic() < deadline:
                            st = next((s for s in reversed(statuses) if s.plan == plan.name
                                       and s.mode in ("ramp", "plan") and s.plan_to_first_setpoint_ms > 0), None)
                            if st is not None:
                                ms.append(st.plan_to_first_setpoint_ms)
                                break
                            if time.monotonic() > resend_at:
                                pub.put(plan)
                                resends += 1
                                resend_at = time.monotonic() + RESEND_S
                            time.sleep(0.01)
                        else:
                            raise RuntimeError(f"plan {plan.name} did not start ({label})")
                        time.sleep(0.3)
                out[f"{label}_first_setpoint_ms_median"] = float(np.median(ms))
                out[f"{label}_first_setpoint_ms_max"] = float(np.max(ms))
            finally:
                stop(*procs, sig=signal.SIGINT)
    finally:
        shutil.rmtree(certs, ignore_errors=True)
    out["gate_adds_ms"] = out["gate_first_setpoint_ms_median"] - out["no_twin_first_setpoint_ms_median"]
    out["signing_adds_ms"] = out["gate_signed_first_setpoint_ms_median"] - out["gate_first_setpoint_ms_median"]
    out["candidates_sent_again"] = resends
    return out


def mirror(seconds: float, follower: str | None = None) -> dict:
    """A real `services.launch mirror` run, recorded, then the latency by cross-correlation.
    follower: the actuator's mirror follower (TSC_MIRROR_FOLLOWER: ruckig, linear); None: its default."""
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        if follower:
            env[MIRROR_FOLLOWER_ENV] = follower
        p = subprocess.Popen([sys.executable, "-m", "services.launch", "mirror", "--no-viewer", "--out-dir", tmp,
                              "--zenoh-port", str(port)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
        try:
            wait_line(p, "actuator: mirror: following", timeout=120)
            time.sleep(seconds)
        finally:
            os.killpg(p.pid, signal.SIGINT)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        mcap = next(Path(tmp).glob("*.mcap"))
        return mirror_latency(mcap)


def mirror_compare(rounds: int, seconds: float, followers=("linear", "ruckig")) -> dict:
    """The followers side by side: `rounds` mirror runs of each, taken in turn (so a change in the
    machine's load falls on both) -> follower -> {figure: [one per run]}."""
    out: dict[str, dict[str, list]] = {f: {} for f in followers}
    for k in range(rounds):
        for f in followers:
            m = mirror(seconds, f)
            for key, value in m.items():
                out[f].setdefault(key, []).append(value)
            print(f"round {k + 1}/{rounds} {f:6s}: shelf -> command {m.get('shelf_to_command_ms', math.nan):.1f} ms "
                  f"(windows: median {m.get('shelf_to_command_ms_median', math.nan):.1f}, "
                  f"p95 {m.get('shelf_to_command_ms_p95', math.nan):.1f})", flush=True)
    for f in followers:   # every run's windows together
        for name in ("shelf_to_twin", "twin_to_command", "shelf_to_command"):
            lags = [x for run in out[f].get(f"{name}_ms_each", []) for x in run]
            if lags:
                out[f][f"{name}_ms_median_all"] = float(np.median(lags))
                out[f][f"{name}_ms_p95_all"] = float(np.percentile(lags, 95))
    return out


def print_mirror_compare(res: dict) -> None:
    print(f"{'':18s}" + "".join(f"{f:>22s}" for f in res))
    for name in ("shelf_to_twin", "twin_to_command", "shelf_to_command"):
        cells = [f"{r.get(f'{name}_ms_median_all', math.nan):6.1f} / {r.get(f'{name}_ms_p95_all', math.nan):5.1f} ms"
                 for r in res.values()]
        print(f"{name.replace('_to_', ' -> '):18s}" + "".join(f"{c:>22s}" for c in cells))
    cells = [f"{np.median(r.get('shelf_to_command_ms', [math.nan])):6.1f} ms" for r in res.values()]
    print(f"{'(whole runs, med.)':18s}" + "".join(f"{c:>22s}" for c in cells))


def main(quick: bool = False) -> dict:
    repeats = 2 if quick == "smoke" else 5 if quick else 20
    res = {"verify": verification(repeats)}
    v = res["verify"]
    print(f"verification of a {v['plan_duration_s']:.0f} s plan: median {v['verify_s_median'] * 1000:.0f} ms "
          f"(max {v['verify_s_max'] * 1000:.0f} ms), {v['x_real_time']:.0f}x real time; "
          f"{v['verify_over_bare']:.2f}x the bare servoed playback ({v['bare_playback_s_median'] * 1000:.0f} ms)")
    res["signing"] = g = signing(repeats, v["verify_s_median"])
    print(f"signed approvals: sign {g['sign_ms_median']:.3f} ms, first check {g['check_first_ms_median']:.3f} ms, "
          f"cached check {g['check_ms_median']:.3f} ms per plan ({g['verdict_bytes']} B verdict): "
          f"{g['share_of_verification'] * 100:.2f} % of the verification; the gate in all {g['gate_total_ms']:.0f} ms")
    res["audit"] = au = audit_watch(2.0 if quick == "smoke" else 5.0 if quick else 10.0)
    print(f"audit CPU: {au['mirror_200hz_core_share'] * 100:.1f} % of a core while the 200 Hz mirror stream passes, "
          f"{au['idle_core_share'] * 100:.1f} % idle")
    res["first_setpoint"] = first_setpoint(2 if quick == "smoke" else 5)
    f = res["first_setpoint"]
    print(f"candidate -> first CAN set-point: {f['gate_first_setpoint_ms_median']:.0f} ms with the gate, "
          f"{f['gate_signed_first_setpoint_ms_median']:.0f} ms with it signed, "
          f"{f['no_twin_first_setpoint_ms_median']:.0f} ms without (the gate adds {f['gate_adds_ms']:.0f} ms, "
          f"signing {f['signing_adds_ms']:.0f} ms)")
    if quick != "smoke":
        res["mirror"] = m = mirror(8.0 if quick else 12.0)
        print(f"mirror ({m['joint']}): shelf -> twin {m.get('shelf_to_twin_ms', math.nan):.1f} ms, -> drive command "
              f"{m.get('shelf_to_command_ms', math.nan):.1f} ms, -> drive actual {m.get('shelf_to_actual_ms', math.nan):.1f} ms")
    return res


if __name__ == "__main__":
    # python -m bench.bench_gate mirror [ROUNDS [SECONDS]]: the mirror followers side by side
    import json

    if sys.argv[1:2] != ["mirror"]:
        raise SystemExit("usage: python -m bench.bench_gate mirror [ROUNDS [SECONDS]]  (all of it: python -m bench gate)")
    r = mirror_compare(int(sys.argv[2]) if len(sys.argv) > 2 else 3, float(sys.argv[3]) if len(sys.argv) > 3 else 12.0)
    print_mirror_compare(r)
    print(json.dumps(r))
