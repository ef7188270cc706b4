"""How good is a learned policy: exactly where the model is known, by greedy episodes otherwise.

On a tabular env with its true model (hallway, grid worlds, Gymnasium's toy
text) the greedy policy's start-state value is solved exactly with
``planning.evaluate_policy`` and set beside the optimal value, so a report
says "95% of optimal" without sampling noise. Other envs run N greedy
episodes in-process through the same path the nodes use (``EnvSession``,
step rows, ``TransitionBuilder``), minus DDS, and report their mean return.

``python -m rl_agent.evaluation POLICY`` prints the report of a saved policy
as JSON; the env and the algorithm come from the policy file's metadata.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from msg_bridge.contract import ActionBatch, EnvInfo, StepBatch
from msg_bridge.errors import InvalidMessage, PolicyFileError, RlError
from msg_bridge.transitions import TransitionBuilder, Transitions
from rl_agent.algorithms import Agent, algorithm_entry, build_agent
from rl_agent.algorithms.planning import evaluate_policy, start_value, value_iteration
from rl_agent.episode_stats import EpisodeStats
from rl_agent.policy_file import load_arrays, restore
from rl_env_sim.envs import BatchEnv, make_env
from rl_env_sim.session import EnvSession

__all__ = ['EvaluationReport', 'BanditRun', 'greedy_policy', 'exact_value', 'run_loop', 'play', 'evaluate', 'main']


@dataclass(frozen=True)
class EvaluationReport:
    env: str
    method: str
    """``exact`` (start value of the greedy policy on the true model) or ``episodes``"""
    value: float
    """exact discounted start value, or mean undiscounted return of the greedy episodes"""
    optimal: float | None = None
    """optimal start value (exact method only)"""
    gamma: float | None = None
    episodes: int = 0

    @property
    def ratio(self) -> float | None:
        return self.value / self.optimal if self.optimal else None

    def as_dict(self) -> dict:
        return {**asdict(self), 'ratio': self.ratio}


def greedy_policy(agent: Agent, num_states: int) -> np.ndarray:
    """The agent's greedy action in every state of a tabular env."""
    states = np.arange(num_states, dtype=np.float64)[:, None]
    return np.asarray(agent.act(states, explore=False), dtype=np.int64).reshape(-1)


def exact_value(agent: Agent, env: BatchEnv, gamma: float) -> tuple[float, float]:
    """(start value of the agent's greedy policy, optimal start value) on the env's true model."""
    model = env.model
    transition, reward = model.transition_matrix(), model.expected_reward()
    policy = greedy_policy(agent, model.num_states)
    learned = start_value(evaluate_policy(transition, reward, policy, gamma), model.initial)
    optimal = start_value(value_iteration(transition, reward, gamma).values, model.initial)
    return learned, optimal


def run_loop(agent: Agent, env: BatchEnv, *, steps: int | None = None, episodes: int | None = None,
             learn: bool = True, seed: int = 0, until: Callable[[EpisodeStats], bool] | None = None,
             on_batch: Callable[[StepBatch, Transitions], object] | None = None) -> EpisodeStats:
    """Run the closed loop in-process, as the env_sim and learner nodes do, until a budget is spent.

    This is the one in-process loop: evaluation, the tests and the benchmarks
    all drive an agent through it, so what they measure is what the nodes do.

    :param steps: stop after this many env steps (summed over envs).
    :param episodes: stop once this many episodes have finished; their returns
        are the last ``episodes`` entries of the result's ``recent``.
    :param learn: update the agent and explore (train mode), else act greedily (eval mode).
    :param until: also stop once this returns True, asked after every batch (e.g. a learning-curve check).
    :param on_batch: called with every step batch and the transitions it completed, once the agent has
        learned from them and before it answers (e.g. to record rewards or the env's ground truth).
    """
    session = EnvSession(env, seed)
    builder = TransitionBuilder(env.action_size)
    stats = EpisodeStats(window=episodes or 100)
    batch = session.reset()
    while (steps is None or stats.steps < steps) and (episodes is None or stats.episodes < episodes):
        transitions, _ = builder.add(batch.to_rows())
        if learn:
            agent.update(transitions)
        stats.add(transitions)
        if on_batch is not None:
            on_batch(batch, transitions)
        if until is not None and until(stats):
            break
        actions = agent.act(batch.observation, explore=learn, env_index=batch.env_index)
        actions = np.asarray(actions).reshape(len(batch), -1)
        batch = session.offer(ActionBatch(batch.env_index, batch.episode, batch.step, actions))
    return stats


@dataclass(frozen=True)
class BanditRun:
    """Per-step arrays (steps, N) of one in-process run of a bandit strategy."""

    reward: np.ndarray
    regret: np.ndarray
    """expected regret of each pull as the env reports it (NaN where the env restarted)"""


def play(env: BatchEnv, agent: Agent, steps: int, seed: int) -> BanditRun:
    """``steps`` batch steps of ``agent`` on a bandit env (a ``BatchEnv`` with ``last_regret``), through ``run_loop``.

    For the testbed, the benchmark curve and the tests: the agent learns from
    the transitions the learner node would build, and every batch step's
    rewards and the env's ground-truth regret are kept.
    """
    rewards: list[np.ndarray] = []
    regrets: list[np.ndarray] = []

    def record(batch: StepBatch, transitions: Transitions) -> None:
        rewards.append(batch.reward.copy())
        regrets.append(env.last_regret().copy())

    run_loop(agent, env, seed=seed, on_batch=record, until=lambda stats: len(rewards) > steps)
    return BanditRun(np.array(rewards[1:]), np.array(regrets[1:]))  # batch 0 is the reset: no pull yet


def evaluate(agent: Agent, env: BatchEnv, gamma: float, episodes: int = 100, seed: int = 0) -> EvaluationReport:
    """Exact evaluation where the env has a known model, else ``episodes`` greedy episodes."""
    if env.model is not None:
        learned, optimal = exact_value(agent, env, gamma)
        return EvaluationReport(env.name, 'exact', learned, optimal, gamma)
    stats = run_loop(agent, env, episodes=episodes, learn=False, seed=seed)
    returns = list(stats.recent)[-episodes:]
    return EvaluationReport(env.name, 'episodes', float(np.mean(returns)), episodes=len(returns))


def _load(path: str) -> tuple[Agent, BatchEnv, dict]:
    """Rebuild the env and the agent a policy file was trained with, and load its arrays.

    :raises PolicyFileError: metadata without a valid env description or config, or bad arrays.
    :raises ConfigError: an algorithm or env this build does not know.
    """
    _, metadata = load_arrays(path)
    try:
        info = EnvInfo.from_dict(metadata.get('env'), what=f'{path}: env')
    except InvalidMessage as error:
        raise PolicyFileError(str(error)) from None
    entry = algorithm_entry(metadata['algorithm'])
    try:
        config = entry.config(**metadata.get('config', {}))
    except TypeError as error:
        raise PolicyFileError(f'{path}: config does not fit {metadata["algorithm"]!r} ({error})') from None
    agent = build_agent(metadata['algorithm'], info, config)
    restore(agent, path, metadata['algorithm'])
    env = make_env(info.env, info.num_envs, info.max_episode_steps, info.options)
    return agent, env, metadata


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description='Evaluation report of a saved ros2_rl policy, as JSON.')
    parser.add_argument('policy', help='policy file (NAME, NAME.npz or NAME.json)')
    parser.add_argument('--episodes', type=int, default=100, help='greedy episodes where no model is known')
    parser.add_argument('--gamma', type=float, help='discount of the exact value (default: the policy\'s own)')
    parser.add_argument('--seed', type=int, default=0, help='seed of the evaluation episodes')
    options = parser.parse_args(argv)
    try:
        agent, env, metadata = _load(options.policy)
    except RlError as error:
        print(f'error: {error}', file=sys.stderr)
        return 2
    gamma = options.gamma if options.gamma is not None else metadata.get('config', {}).get('gamma', 0.99)
    report = evaluate(agent, env, gamma, options.episodes, options.seed)
    print(json.dumps({**report.as_dict(), 'algorithm': metadata['algorithm'], 'steps': metadata.get('steps')}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
