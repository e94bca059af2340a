"""twin.vec_process.VecProcess: the vectorised twin in a forked child, with real MuJoCo and real processes.

Bit for bit VecBHR in this process (every array of every step, the infos), errors of the child raised
here as themselves, and the child's life: it survives Ctrl-C, its death is a clear error, and it ends
when its parent dies. The Trainer runs on it in tests/test_vec_bhr.py
(test_the_twin_stepped_beside_the_update_changes_no_bit).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest

from tests.test_vec_bhr import AGENTS, actions, make
from twin.contract import step_info
from twin.vec_bhr import NotVectorisable, VecBHR
from twin.vec_process import VecProcess

BHR = "tsc/BHRSteer-v0"


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) counts as gone
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(")")[-1].split()[0] != "Z"


def test_a_vec_process_steps_as_the_vec_bhr_in_this_process():
    agents = AGENTS[:6]
    here = VecBHR([make(kw, lim) for kw, lim, _ in agents], nthread=1)
    there = VecProcess([make(kw, lim) for kw, lim, _ in agents], nthread=1)
    try:
        assert there.n == here.n == 6 and there._proc.pid != os.getpid()
        for i, (_, _, opts) in enumerate(agents):
            a, b = here.reset(i, seed=i, options=opts), there.reset(i, seed=i, options=opts)
            assert np.array_equal(a[0], b[0]) and step_info(a[1]) == step_info(b[1])
        mask = np.array([True, False, True, True, True, True])
        for k, act in enumerate(actions(6, 45)):
            m = None if k % 3 else mask
            want = here.step(act, m)
            got = there.step_async(act, m).result() if k % 2 else there.step(act, m)
            for x, y in zip(want[:4], got[:4]):
                assert np.array_equal(x, y), k
            assert np.array_equal(want[4].terms, got[4].terms)
            assert [step_info(want[4][i]) for i in want[4].ids] == [step_info(got[4][i]) for i in got[4].ids]
            for i in np.flatnonzero(want[2] | want[3]):
                assert np.array_equal(here.reset(int(i), seed=k)[0], there.reset(int(i), seed=k)[0])
    finally:
        there.close()
    there.close()                                         # twice is fine
    assert not alive_child(there)


def alive_child(vec: VecProcess) -> bool:
    return vec._proc is not None and vec._proc.is_alive()


def test_the_childs_errors_are_raised_here_and_it_goes_on():
    vec = VecProcess([gym.make(BHR), gym.make(BHR, tsc=True)], nthread=1)
    try:
        with pytest.raises(gym.error.ResetNeeded, match="reset"):
            vec.step(np.zeros((2, 6)))
        vec.reset(0, seed=0)
        vec.reset(1, seed=1)
        bad = np.zeros((2, 6))
        bad[1, 2] = np.nan
        pending = vec.step_async(bad)
        with pytest.raises(ValueError, match="agent 1: action contains NaN"):
            pending.result()
        with pytest.raises(ValueError, match="NaN"):      # the same error again, not a hang
            pending.result()
        obs, *_ = vec.step(np.zeros((2, 6)))              # the child is still there
        assert obs.shape == (2, 10) and np.isfinite(obs).all()
    finally:
        vec.close()


def test_envs_it_cannot_step_are_refused_and_no_child_is_left():
    with pytest.raises(NotVectorisable, match="not a tsc/BHRSteer-v0 env"):
        VecProcess([gym.make("Pendulum-v1")])
    time.sleep(0.1)
    import multiprocessing as mp
    assert not [p for p in mp.active_children() if p.name == "vec-twin"]


def test_ctrl_c_leaves_the_child_stepping_and_its_death_is_a_clear_error():
    vec = VecProcess([gym.make(BHR)], nthread=1)
    try:
        vec.reset(0, seed=0)
        os.kill(vec._proc.pid, signal.SIGINT)             # as a terminal's Ctrl-C reaches the group
        time.sleep(0.2)
        assert vec.step(np.zeros((1, 6)))[0].shape == (1, 10)
        os.kill(vec._proc.pid, signal.SIGKILL)
        vec._proc.join(5)
        with pytest.raises(ChildProcessError, match=r"vectorised twin's process \(pid \d+\) ended \(exit code -9\)"):
            vec.step(np.zeros((1, 6)))
    finally:
        vec.close()


PARENT = """
import os, signal, sys, gymnasium as gym
import twin.envs
from twin.vec_process import VecProcess
signal.signal(signal.SIGTERM, lambda *a: None)   # as a service's shutdown flag: fork copies it
vec = VecProcess([gym.make("tsc/BHRSteer-v0")], nthread=1)
vec.reset(0, seed=0)
print(vec._proc.pid, flush=True)
sys.stdin.readline()
if sys.argv[1] == "kill":
    os.kill(os.getpid(), 9)      # dies without a word to the child
sys.exit(3)                      # or ends as a script does, the VecProcess still open
"""


@pytest.mark.parametrize("how, code", [("kill", -9), ("exit", 3)])
def test_the_child_ends_with_its_parent(how, code):
    p = subprocess.Popen([sys.executable, "-c", PARENT, how], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        child = int(p.stdout.readline())
        assert alive(child)
        p.stdin.write("\n")
        p.stdin.flush()
        assert p.wait(20) == code
        deadline = time.monotonic() + 10
        while alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(child), "the twin's child outlived its parent"
    finally:
        p.kill()
