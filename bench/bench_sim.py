"""Sim figures: env steps/s against bare mj_step, lock-step steps/s against a raw zenoh get loop.

    python -m bench sim [--quick]

1. In-process env steps/s of tsc/BHRSteer-v0 and tsc/PlanarTrack-v0 (TSC on), each as a ratio to
   bare `mujoco.mj_step` on the same model in the same run. A BHR env step is one 0.125 s control
   period = 25 physics steps, so its ratio is at most 1/25; the planar arm is kinematic (as the
   paper's own script) and its env step is one mj_kinematics.
2. Lock-step steps/s over the bus (RemoteEnv -> sim service process -> reply), as a ratio to a
   raw zenoh-python `session.get` loop against a process that answers at once with a reply of the
   same size, on the same loopback in the same run (target >= 0.6). A BHR step costs 25 physics
   steps of compute on top of the round trip, so its ratio is bound by the twin, not the bus.

Baseline and subject are measured in alternating 0.1 s bursts (2 shared cores: the load moves).
"""
from __future__ import annotations

import sys
import time

import gymnasium as gym
import mujoco
import numpy as np

from bench.processes import spawn, stop, wait_line
from schemas import topics
from services.bus import free_port

# A raw zenoh queryable that answers every query with a canned SimStepReply (the baseline server).
RAW_SERVER = r"""
import sys, zenoh, json, threading
from schemas import topics
port, size = int(sys.argv[1]), int(sys.argv[2])
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/exit_on_failure", "false")
conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}", "tcp/127.0.0.1:0"]))
conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
payload = b"x" * size
s = zenoh.open(conf)
q = s.declare_queryable(topics.SIM_STEP, lambda query: query.reply(query.key_expr, payload))
print("raw: ready", flush=True)
threading.Event().wait()
"""


def _interleaved(fns: dict, seconds: float, burst: float = 0.1) -> dict:
    """Rates of several loops measured in alternating short bursts, so that a machine whose load
    changes (2 shared cores) slows baseline and subject alike and their ratio stays meaningful."""
    n = dict.fromkeys(fns, 0)
    t = dict.fromkeys(fns, 0.0)
    end = time.perf_counter() + seconds * len(fns)
    while time.perf_counter() < end or min(n.values()) < 20:
        for name, fn in fns.items():
            t0 = time.perf_counter()
            while True:
                fn()
                n[name] += 1
                if time.perf_counter() - t0 >= burst:
                    break
            t[name] += time.perf_counter() - t0
    return {name: n[name] / t[name] for name in fns}


def in_process(seconds: float) -> dict:
    import twin.envs  # noqa: F401

    out = {}
    for env_id, label in (("tsc/BHRSteer-v0", "bhr"), ("tsc/PlanarTrack-v0", "planar")):
        env = gym.make(env_id, tsc=True)
        u = env.unwrapped
        m, d = u.model, mujoco.MjData(u.model)
        rng = np.random.default_rng(0)
        actions = rng.uniform(env.action_space.low, env.action_space.high, (4096,) + env.action_space.shape)
        env.reset(seed=0)
        i = [0]

        def step():
            _, _, te, tr, _ = env.step(actions[i[0] & 4095])
            i[0] += 1
            if te or tr:
                env.reset()

        rates = _interleaved({"mj_step": lambda: mujoco.mj_step(m, d), "env": step}, seconds)
        out[label] = {"mj_step_per_s": rates["mj_step"], "env_step_per_s": rates["env"],
                      "ratio": rates["env"] / rates["mj_step"], "substeps": getattr(u, "n_substeps", 1)}
    return out


def lockstep(seconds: float) -> dict:
    """The raw echo server and the sim service run at once on two separate zenoh networks
    (ports), so both answer on the registered key and the loops can be interleaved."""
    from schemas.gen import tsc_pb2 as tsc
    from services.bus import Bus, make_config
    from twin.contract import step_info
    from twin.remote import RemoteEnv
    import twin.envs  # noqa: F401

    probe = gym.make("tsc/BHRSteer-v0", tsc=True)
    probe.reset(seed=0)
    o, r, te, tr, info = probe.step(np.zeros(6))
    reply = tsc.SimStepReply(observation=o.tolist(), reward=r)
    step_info(info).to_proto(reply.info)
    size = len(reply.SerializeToString())     # the raw echo answers with a reply of the same size
    raw_port, sim_port = free_port(), free_port()
    raw = spawn(["-c", RAW_SERVER, str(raw_port), str(size)], raw_port)
    sim = spawn(["-m", "services.sim", "--no-mirror", "--no-plan"], sim_port)
    try:
        wait_line(raw, "raw: ready", 30.0)
        wait_line(sim, "sim: ready", 30.0)
        with Bus.open("bench", make_config(raw_port)) as raw_bus, Bus.open("bench", make_config(sim_port)) as bus:
            request = tsc.SimStepRequest(action=[0.01] * 6, session="bench").SerializeToString()
            session = raw_bus.session
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:   # wait for the route to the queryable
                if any(rep.ok is not None for rep in session.get(topics.SIM_STEP, payload=request, timeout=1.0)):
                    break

            def raw_get():
                for rep in session.get(topics.SIM_STEP, payload=request, timeout=5.0):
                    rep.ok.payload.to_bytes()

            querier = session.declare_querier(topics.SIM_STEP, timeout=5.0)

            def raw_querier():
                for rep in querier.get(payload=request):
                    rep.ok.payload.to_bytes()

            loops = {"raw_get": raw_get, "raw_querier": raw_querier}
            for env_id, label in (("tsc/BHRSteer-v0", "bhr"), ("tsc/PlanarTrack-v0", "planar")):
                env = RemoteEnv(bus, env_id, tsc=True)
                env.reset(seed=0)
                a = np.zeros(env.action_space.shape)

                def step(env=env, a=a):
                    _, _, te, tr, _ = env.step(a)
                    if te or tr:
                        env.reset()

                loops[label] = step
            rates = _interleaved(loops, seconds)
    finally:
        stop(raw, sim, timeout=10.0)
    out = {"raw_get_per_s": rates["raw_get"], "raw_querier_per_s": rates["raw_querier"], "reply_bytes": size}
    for label in ("bhr", "planar"):
        out[label] = {"lockstep_per_s": rates[label], "ratio_to_raw_get": rates[label] / rates["raw_get"]}
    return out


def main(quick: bool = False) -> dict:
    seconds = 0.2 if quick == "smoke" else 0.5 if quick else 3.0
    res = {"in_process": in_process(seconds), "lockstep": lockstep(seconds)}
    ip, ls = res["in_process"], res["lockstep"]
    print(f"{'figure':<46}{'value':>14}{'baseline':>14}{'ratio':>9}")
    for label in ("bhr", "planar"):
        r = ip[label]
        print(f"{label + ' env steps/s in-process (TSC on)':<46}{r['env_step_per_s']:>14,.0f}"
              f"{r['mj_step_per_s']:>14,.0f}{r['ratio']:>9.3f}   vs bare mj_step, same model"
              + (f" ({r['substeps']} substeps per env step)" if r["substeps"] > 1 else ""))
    for label in ("bhr", "planar"):
        r = ls[label]
        print(f"{label + ' lock-step steps/s over the bus':<46}{r['lockstep_per_s']:>14,.0f}"
              f"{ls['raw_get_per_s']:>14,.0f}{r['ratio_to_raw_get']:>9.3f}   vs raw zenoh get loop")
    print(f"{'raw zenoh querier loop (for reference)':<46}{ls['raw_querier_per_s']:>14,.0f}"
          f"{ls['raw_get_per_s']:>14,.0f}{ls['raw_querier_per_s'] / ls['raw_get_per_s']:>9.3f}"
          f"   reply {ls['reply_bytes']} bytes")
    return res


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
