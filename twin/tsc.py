"""The Twin Synchro-Control reward as a Gymnasium wrapper: vanilla and TSC differ by one flag.

    r_p = -λ ln( max(ε, (1/n) Σ η_i (θ_i - θ̂_i)²) )    eq. 6a / 12   (exp1, error "square")
    r_p = -λ ln( max(ε, (1/n) Σ η_i |θ_i - θ̂_i|) )     eq. 6b / 16   (exp2, error "abs")

θ_i is the accumulated action of joint i (eq. 7: the commanded angle, StepInfo.theta_cmd_rad),
θ̂_i the demonstration resampled to the env's steps (exp2) or track points (exp1), indexed by
StepInfo.demo_index: exp2 step t (1-based) meets sample t-1, so the episode's first step is
compared with the demo's start and its last with the demo's end however long the take was;
exp1 every step at track point k meets sample k. Errors are in DEGREES, as in the paper: r_p = 0 exactly when the mean
(weighted) error is 1° (or 1 deg²) and rises sharply below that. ε (task `tsc.eps`, default 0.1,
in deg or deg²) bounds the reward when the error is zero: r_p ≤ -λ ln ε (= 2.3 λ for ε = 0.1).

The wrapper adds r_p to the reward and reports it in StepInfo.reward_terms as "r_p" (and as
"r3" for the BHR env, the paper's name there).

`PotentialShaping` is the principled baseline for "reward from the demonstration" (Ng, Harada and
Russell 1999): with the potential Φ(s) = r_p(s), the TSC term of a state, it adds
    F = γ Φ(s') - Φ(s)          (Φ = 0 past a terminal state)
which provably leaves the optimal policy of the task's own reward unchanged, where TSC's r_p does
not. It reports F as "F" in the reward terms.
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from twin.contract import step_info
from twin.demo import Demo


def tsc_reward(theta_rad: np.ndarray, demo_rad: np.ndarray, eta: np.ndarray, lam: float,
               error: str = "abs", eps: float = 0.1) -> float:
    """r_p for one step (angles in radians in, errors taken in degrees)."""
    one = np.ones(1)
    return float(tsc_reward_batch(np.asarray(theta_rad, dtype=float)[None], np.asarray(demo_rad, dtype=float)[None],
                                  np.asarray(eta, dtype=float)[None], lam * one, np.array([error == "square"]),
                                  eps * one)[0])


def tsc_reward_batch(theta_rad: np.ndarray, demo_rad: np.ndarray, eta: np.ndarray, lam: np.ndarray,
                     square: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """r_p for many agents at once (twin.vec_bhr), eq. 6a / 6b per row: theta_rad, demo_rad and eta
    (n, joints); lam, eps and square (True: error "square") (n,). tsc_reward is this with n = 1.

    The weighted sum runs joint by joint in order, vectorised over the agents (the BLAS dot the
    one-agent form used to call gave the same bits, checked with this build's OpenBLAS), and the
    logarithm stays libm's math.log per agent: numpy's SIMD log loops need not round alike.
    """
    diff = np.degrees(theta_rad - demo_rad)
    e = np.where(square[:, None], diff * diff, np.abs(diff))
    p = eta * e
    total = p[:, 0]
    for j in range(1, p.shape[1]):
        total = total + p[:, j]
    mean = total / p.shape[1]
    return np.array([-lm * math.log(max(ep, m)) for lm, ep, m in zip(lam.tolist(), eps.tolist(), mean.tolist())])


class TSCReward(gym.Wrapper):
    """Adds the TSC term r_p to a twin env's reward (see module doc)."""

    def __init__(self, env: gym.Env, demo: Demo, n_samples: int, lam: float, eta, error: str = "abs",
                 eps: float = 0.1, alias: str | None = None, anneal_episodes: int = 0):
        """anneal_episodes K > 0: lambda falls linearly from its value in the first episode to 0 at
        episode K and stays there (lambda_k = lambda (1 - k / K)), counted by this wrapper's resets: the
        demonstration guides early training, and the task's own reward alone shapes the end, so a
        demonstration's bias (a calibration offset) cannot pull the final policy off the goal."""
        super().__init__(env)
        if error not in ("abs", "square"):
            raise ValueError("error must be 'abs' (eq. 6b) or 'square' (eq. 6a)")
        if anneal_episodes < 0:
            raise ValueError(f"anneal_episodes must be >= 0, got {anneal_episodes}")
        self.anneal_episodes = int(anneal_episodes)
        self.episodes_started = 0
        self.lam0 = float(lam)
        self.demo = demo
        self.reference = demo.resample(n_samples)          # (n_samples, joints) radians
        self.lam, self.error, self.eps, self.alias = float(lam), error, float(eps), alias
        self.eta = np.asarray(eta, dtype=float)
        if self.eta.shape != (self.reference.shape[1],):
            raise ValueError(f"eta needs {self.reference.shape[1]} values, got {self.eta.shape}")

    def reset(self, **kwargs):
        if self.anneal_episodes:
            k = self.episodes_started
            self.lam = self.lam0 * max(0.0, 1.0 - k / self.anneal_episodes)
        self.episodes_started += 1
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        si = step_info(info)
        k = min(si.demo_index, len(self.reference) - 1)
        r_p = tsc_reward(si.theta_cmd_rad, self.reference[k], self.eta, self.lam, self.error, self.eps)
        terms = si.reward_terms
        terms["r_p"] = r_p
        if self.alias:
            terms[self.alias] = r_p
        return obs, float(reward) + r_p, terminated, truncated, info


class PotentialShaping(gym.Wrapper):
    """Potential-based shaping with Φ = the TSC term r_p of the state (see module doc)."""

    def __init__(self, env: gym.Env, demo: Demo, n_samples: int, lam: float, eta, error: str = "abs",
                 eps: float = 0.1, gamma: float = 0.99):
        super().__init__(env)
        self.tsc = TSCReward(env, demo, n_samples, lam, eta, error, eps)   # only its Φ is used
        self.gamma = float(gamma)
        self._phi = 0.0

    def phi(self, info) -> float:
        si = step_info(info)
        t = self.tsc
        k = min(si.demo_index, len(t.reference) - 1)
        return tsc_reward(si.theta_cmd_rad, t.reference[k], t.eta, t.lam, t.error, t.eps)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._phi = self.phi(info)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        phi_next = 0.0 if terminated else self.phi(info)
        f = self.gamma * phi_next - self._phi
        self._phi = phi_next
        step_info(info).reward_terms["F"] = f
        return obs, float(reward) + f, terminated, truncated, info
