"""The vectorised twin (twin.vec_bhr.VecBHR) in a child process of its own: the same calls, the same bits.

The batched learner steps the twin on a second thread while it updates (cfg.vec_overlap). MuJoCo's
physics runs there without the GIL, but the rest of a VecBHR step is numpy and Python over small
arrays (about half of its ~0.85 ms at 10 agents), and while it runs the learner's thread waits for
the GIL between its torch calls: at 10 agents the update took 1.65-1.73 ms in the loop against
1.2 ms alone. VecProcess runs the VecBHR in a forked child instead, so the two share no interpreter
(BENCHMARKS.md, learner):

    vec = VecProcess(envs, nthread=1)     # forks now; envs are the trainer's solo envs
    obs_i, info_i = vec.reset(i, seed=s)
    obs, reward, terminated, truncated, infos = vec.step(actions, mask)   # as VecBHR.step
    pending = vec.step_async(actions, mask)     # the child steps while this process goes on ...
    obs, reward, terminated, truncated, infos = pending.result()          # ... and this waits for it
    vec.close()

A step is one message each way on a pipe (the actions and mask there; the arrays of the result and
of its VecInfos back, ~1 KB at 10 agents). The child's VecBHR is built from the child's copies of
the envs, so everything a solo env holds (its demo, its wrappers, its MjModel) arrives by fork, not
by pickling. The parent's own envs stay as they were at the fork: the child's copies are the ones
that reset and step, and VecBHR already leaves a solo env at its reset between resets.

What crosses back is what VecBHR computed, as arrays: every agent gets the same bits as with the
VecBHR in this process (tests/test_vec_process.py, tests/test_vec_bhr.py). An error in the child (a
NaN action, a step before a reset) is raised here as the same exception type, and the child goes on;
a child that dies raises ChildProcessError. The child ignores Ctrl-C's SIGINT (a terminal sends it
to the whole process group, and this process may still checkpoint and evaluate through the child),
and ends with this process: at exit it is told to close, and if this process is killed its end of
the pipe closes.

Fork copies this process whole, threads aside: the child runs only MuJoCo and numpy over its envs,
which must not need a thread or a socket of this process. BHRSteer envs made in-process need
neither; the remote sim's envs (RemoteEnv, over the bus) are not vectorisable in the first place.
"""
from __future__ import annotations

import atexit
import multiprocessing as mp
import multiprocessing.util  # noqa: F401  (registers its exit hook now, so _close_all's runs first)
import os
import signal
import weakref

import numpy as np

from twin.vec_bhr import VecBHR, VecInfos

# The VecInfos fields that cross the pipe, after the step's own four arrays.
_INFO_FIELDS = ("ids", "_t", "_joints", "_theta", "_wheel", "_dist", "_terms")


def _serve(envs, nthread: int | None, conn, parent_end) -> None:
    """The child: build the VecBHR from its copies of the envs, then answer calls until told to stop
    or until the parent's end of the pipe closes (the parent exited)."""
    parent_end.close()                 # so that EOF arrives here when the parent goes
    # Ctrl-C reaches the whole process group: the parent then stops its run (and checkpoints), and may
    # still evaluate through this child, so the child must not die of it. Its life is the parent's: it
    # ends when the pipe closes. SIGTERM ends it as it ends any process (fork copied the parent's
    # handlers, e.g. a service's shutdown flag, which would keep it alive where multiprocessing stops
    # a daemon child with SIGTERM at exit).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        vec = VecBHR(envs, nthread)
    except Exception as e:             # NotVectorisable and the like: the parent raises it
        _send_error(conn, e)
        return
    conn.send(("ok", {"n": vec.n, "period_s": vec.period_s, "target_deg": vec.target_deg,
                      "has_term": vec.has_term, "nthread": vec.nthread}))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        op = msg[0]
        try:
            if op == "step":
                obs, rew, term, trunc, infos = vec.step(msg[1], msg[2])
                out = (obs, rew, term, trunc, *(getattr(infos, f) for f in _INFO_FIELDS))
            elif op == "reset":
                out = vec.reset(msg[1], seed=msg[2], options=msg[3])
            elif op == "close":
                vec.close()
                conn.send(("ok", None))
                return
            else:
                raise ValueError(f"VecProcess: unknown call {op!r}")
        except Exception as e:
            _send_error(conn, e)
            continue
        conn.send(("ok", out))


def _send_error(conn, e: Exception) -> None:
    """The exception itself, or (one that does not pickle) a RuntimeError with its type and text."""
    try:
        conn.send(("error", e))
    except Exception:
        conn.send(("error", RuntimeError(f"in the vectorised twin's process: {type(e).__name__}: {e}")))


class PendingStep:
    """A step the child is working on: result() waits for it, once, and returns VecBHR.step's tuple."""

    def __init__(self, vec: "VecProcess"):
        self._vec, self._out, self._error = vec, None, None

    def result(self):
        if self._out is None and self._error is None:
            vec = self._vec
            try:
                obs, rew, term, trunc, *fields = vec._answer()
                self._out = (obs, rew, term, trunc, VecInfos(vec, *fields))
            except Exception as e:
                self._error = e
            finally:
                vec._pending = None
        if self._error is not None:
            raise self._error
        return self._out


_LIVE: "weakref.WeakSet[VecProcess]" = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    """At exit, each child is told to close its envs and end (registered after multiprocessing's own
    exit hook, so it runs before that one stops daemon children with SIGTERM)."""
    for vec in list(_LIVE):
        if vec._owner == os.getpid():
            vec.close()


class VecProcess:
    """A VecBHR over `envs` in a forked child (see the module doc); the interface the Trainer uses:
    n, envs, reset(i, seed=, options=), step(actions, mask), close(), and what VecInfos reads."""

    def __init__(self, envs: list, nthread: int | None = None):
        self.envs = list(envs)
        self.nthread_asked = nthread
        self._conn = None
        self._proc = None
        self._pending: PendingStep | None = None
        self._owner = os.getpid()      # a forked copy of this object (in some other child) must not close it
        self._start()

    def _start(self) -> None:
        ctx = mp.get_context("fork")
        parent_end, child_end = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(self.envs, self.nthread_asked, child_end, parent_end),
                                 name="vec-twin", daemon=True)
        self._proc.start()
        child_end.close()
        self._conn = parent_end
        try:
            meta = self._answer()
        except BaseException:            # NotVectorisable and the like, raised in the child
            self._proc.join(timeout=5)
            self._conn.close()
            self._proc = None
            raise
        self.n, self.period_s, self.target_deg = meta["n"], meta["period_s"], meta["target_deg"]
        self.has_term, self.nthread = meta["has_term"], meta["nthread"]
        _LIVE.add(self)

    def _send(self, msg: tuple) -> None:
        try:
            self._conn.send(msg)
        except OSError as e:                 # BrokenPipeError: the child is gone
            raise self._gone() from e

    def _answer(self):
        try:
            status, value = self._conn.recv()
        except (EOFError, OSError) as e:
            raise self._gone() from e
        if status == "error":
            raise value
        return value

    def _gone(self) -> ChildProcessError:
        self._proc.join(timeout=1)
        return ChildProcessError(f"the vectorised twin's process (pid {self._proc.pid}) ended "
                                 f"(exit code {self._proc.exitcode})")

    def reset(self, i: int, *, seed: int | None = None, options: dict | None = None):
        if self._pending is not None:
            self._pending.result()
        self._send(("reset", int(i), seed, options))
        return self._answer()

    def step(self, actions: np.ndarray, mask: np.ndarray | None = None):
        """As VecBHR.step: sends the step and waits for it."""
        return self.step_async(actions, mask).result()

    def step_async(self, actions: np.ndarray, mask: np.ndarray | None = None) -> "PendingStep":
        """Sends the step and returns at once; the child steps while this process goes on, and
        result() waits for it. One step (or call) at a time: the next call waits for this one."""
        if self._pending is not None:
            self._pending.result()
        self._send(("step", np.asarray(actions), None if mask is None else np.asarray(mask, dtype=bool)))
        self._pending = PendingStep(self)
        return self._pending

    def close(self) -> None:
        """Ends the child (its solo envs closed); safe to call twice."""
        if self._proc is None:
            return
        try:
            if self._pending is not None:
                self._pending.result()
            self._send(("close",))
            self._answer()
        except Exception:              # a dead child, or the last step's own error: it goes either way
            pass
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._conn.close()
        self._proc = None

    def __del__(self):
        if getattr(self, "_proc", None) is not None and self._owner == os.getpid():
            self.close()
