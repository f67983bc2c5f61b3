"""The residual reward (the paper's RL+res, after Johannink et al. 2019): R(S, a) - R_SnP(S).

At every step the expert's action is tried first from the same state, its reward taken, and the state put back
exactly (soil, particles, poses, counters, scenarios, generators, frozen envs); then the agent's action runs.
The learner is rewarded for doing better than the expert would have from where it stands, and the expert's
knowledge enters an on-policy learner without a data set. The cost: one extra action simulated per step (about
twice the simulation time), plus the expert's planning. ``agpnet train`` uses it as ``+res`` (``policies.train``).
"""

from __future__ import annotations

import numpy as np

from agpnet_taichi.env import GradingVectorEnv


def _check_venv(venv) -> None:
    if not isinstance(venv, GradingVectorEnv):
        msg = f"venv must be a GradingVectorEnv (save_state/restore_state and .core), got {type(venv).__name__}"
        raise ValueError(msg)  # noqa: TRY004


def _check_expert(expert) -> None:
    if not callable(getattr(expert, "act", None)):
        msg = f"expert must have act(obs (B, C, rows, cols)) -> actions (B, 2), got {type(expert).__name__}"
        raise ValueError(msg)  # noqa: TRY004


def peek_rewards(venv: GradingVectorEnv, actions) -> np.ndarray:
    """Rewards (B,) float64 that ``actions`` would get from ``venv``'s current state, which is left exactly as
    it was (``GradingVectorEnv.peek_rewards``: the MDP step alone, no observation or autoreset, so an env that
    sits the step out, reset there (NEXT_STEP) or frozen (DISABLED), gives 0, and an ending episode's reward is
    the one the env would give)."""
    _check_venv(venv)
    return venv.peek_rewards(venv.core.check_actions(actions))  # a ValueError before anything changes


def expert_rewards(venv: GradingVectorEnv, expert, obs: np.ndarray | None = None) -> np.ndarray:
    """Rewards (B,) float64 of ``expert`` acting once from ``venv``'s current state (``peek_rewards``).
    ``obs`` is the observation it acts on (default ``venv.core.observe()``, what the last step or reset
    returned)."""
    _check_venv(venv)
    _check_expert(expert)
    if obs is None:
        obs = venv.core.observe()
    return peek_rewards(venv, expert.act(obs))


class ResidualReward:
    """A ``GradingVectorEnv`` whose reward is the agent's less the expert's from the same state.

    ``reset`` and the spaces are the env's; ``step(actions)`` checks the actions, peeks at the expert's reward
    (``peek_rewards`` of its action on the last observation returned), then steps the agent's actions and returns
    reward - expert_reward. ``info["env_reward"]`` keeps the env's own reward, ``info["expert_reward"]`` the
    expert's and ``info["expert_action"]`` its action (each with its ``_key`` mask, all True), so that the paper's
    metrics stay measurable. In NEXT_STEP and DISABLED mode an env that sits the step out (reset, or frozen) gets
    0 from both, a residual of 0."""

    def __init__(self, venv: GradingVectorEnv, expert):
        _check_venv(venv)
        _check_expert(expert)
        self.env, self.expert = venv, expert
        self.num_envs = venv.num_envs
        self.observation_space, self.action_space = venv.observation_space, venv.action_space
        self.single_observation_space = venv.single_observation_space
        self.single_action_space = venv.single_action_space
        self.metadata = venv.metadata
        self._obs: np.ndarray | None = None

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, actions):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        actions = self.env.core.check_actions(actions)
        expert_action = self.env.core.check_actions(self.expert.act(self._obs))
        expert_reward = peek_rewards(self.env, expert_action)
        obs, reward, terminated, truncated, info = self.env.step(actions)
        self._obs = obs
        every = np.ones(self.num_envs, bool)  # Gymnasium's vector info: each key with its _key mask
        info = {**info, "env_reward": reward.copy(), "_env_reward": every, "expert_reward": expert_reward,
                "_expert_reward": every.copy(), "expert_action": expert_action, "_expert_action": every.copy()}
        return obs, reward - expert_reward, terminated, truncated, info

    def save_state(self) -> dict:
        return {"env": self.env.save_state(), "obs": None if self._obs is None else self._obs.copy()}

    def restore_state(self, state: dict) -> None:
        self.env.restore_state(state["env"])
        self._obs = None if state["obs"] is None else state["obs"].copy()

    def close(self) -> None:
        self.env.close()


__all__ = ["ResidualReward", "expert_rewards", "peek_rewards"]
