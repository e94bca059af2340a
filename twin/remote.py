"""RemoteEnv: a Gymnasium env whose twin runs in the sim service (lock-step over the bus).

The library side of the lock-step link, so that any process (the learner, the experiments,
tests, benches) can step a remote twin without importing the sim service. It opens nothing
itself: it takes the caller's bus, anything with `querier(key, timeout)` returning an object
with `call(request) -> reply` (services.bus.Bus is one).

    with Bus.open("learner", config) as bus:
        env = RemoteEnv(bus, "tsc/BHRSteer-v0", task="steer_left_30", tsc=True)
        obs, info = env.reset(seed=0)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Make kwargs travel as JSON (options_json), except a `demo` given as a twin.demo.Demo, which
travels as the tsc.Demonstration itself (a demo given as a path must be readable on the sim
host). The replies are typed (tsc.TwinStepInfo -> twin.contract.StepInfo in info["twin"], the
spaces as tsc.TwinEnvSpec); observations, rewards and every figure are float64 on both sides: a
remote rollout is bit-identical to an in-process one with the same seed and actions. Each RemoteEnv has its own session on the
service (its own env there), so several agents can share one sim service.

The spaces come from the service: the constructor sends one reset (no seed) to learn them.
`reset(options=...)` is passed to the env's reset.
"""
from __future__ import annotations

import json
import time
import uuid

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from twin.contract import EnvSpec, StepInfo, make_info
from twin.demo import Demo


class RemoteEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, bus, env_id: str, timeout: float = 10.0, session: str | None = None, **make_kwargs):
        self.env_id = env_id
        self.task = str(make_kwargs.pop("task", "") or "")
        self.make_kwargs = make_kwargs
        self.session = session or f"{bus.service}-{uuid.uuid4().hex[:12]}"
        self._reset_q = bus.querier(topics.SIM_RESET, timeout)
        self._step_q = bus.querier(topics.SIM_STEP, timeout)
        self._step_req = tsc.SimStepRequest(session=self.session)
        self.control_period_s = None
        self.start_joints_rad = None
        self._spaces_known = False
        self._demo_cache: tuple[Demo, tsc.Demonstration] | None = None
        self._wait_for_service(timeout)
        self.reset()  # learn the spaces from the service

    def _wait_for_service(self, timeout: float) -> None:
        """Until the sim's queryables are reachable: a query sent before discovery has met them
        gets no reply at once (a client started beside the sim would fail by chance)."""
        deadline = time.monotonic() + timeout
        for q in (self._reset_q, self._step_q):
            matched = getattr(q, "matched", None)       # a querier that cannot tell is taken as ready
            while matched is not None and not matched():
                if time.monotonic() > deadline:
                    raise TimeoutError(f"RemoteEnv {self.env_id}: no sim service answers {q.key} "
                                       f"within {timeout} s (is python -m services.sim running?)")
                time.sleep(0.005)

    def _call_reset(self, seed, options) -> tuple[np.ndarray, dict]:
        kw = dict(self.make_kwargs)
        demo = kw.pop("demo", None)
        if options:
            kw["reset_options"] = options
        req = tsc.SimResetRequest(env_id=self.env_id, seed=-1 if seed is None else int(seed), task=self.task,
                                  session=self.session)
        if isinstance(demo, Demo):
            req.demo.CopyFrom(self._demo_msg(demo))    # the demonstration itself, no shared disk needed
        elif demo is not None:
            kw["demo"] = str(demo)                     # a path the sim host reads
        req.options_json = json.dumps(kw)
        reply = self._reset_q.call(req)
        if reply.error:
            raise RuntimeError(f"sim reset of {self.env_id}: {reply.error}")
        spec = EnvSpec.from_proto(reply.spec)
        if not self._spaces_known:
            self.observation_space = spaces.Box(spec.obs_low, spec.obs_high, dtype=np.float64)
            self.action_space = spaces.Box(spec.act_low, spec.act_high, dtype=np.float64)
            self._spaces_known = True
        self.control_period_s = spec.control_period_s
        self.start_joints_rad = spec.start_joints_rad
        return np.array(reply.observation, dtype=np.float64), make_info(StepInfo.from_proto(reply.info))

    def _demo_msg(self, demo: Demo) -> tsc.Demonstration:
        if self._demo_cache is None or self._demo_cache[0] is not demo:
            self._demo_cache = (demo, demo.to_proto())
        return self._demo_cache[1]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._call_reset(seed, options)

    def step(self, action):
        req = self._step_req
        del req.action[:]
        req.action.extend(np.asarray(action, dtype=np.float64).ravel().tolist())
        reply = self._step_q.call(req)
        if reply.error:
            raise RuntimeError(f"sim step of {self.env_id}: {reply.error}")
        return (np.array(reply.observation, dtype=np.float64), reply.reward, reply.terminated, reply.truncated,
                make_info(StepInfo.from_proto(reply.info)))
