"""One learner, two env nodes (first env indices 0 and 1000): per-env statistics follow the env index.

The bandits keep statistics per env and policy search runs perturbation
pairs per env, so an agent that keyed them by row order would crash (IndexError) on the second node's indices or
learn one node's envs into the other's rows. Each test runs real env_sim
nodes and a learner over DDS, then judges the saved policy against ground
truth the test rebuilds itself: the arm means it gave the env nodes, or each
contextual env's weights redrawn from the node's seed. The bounds hold with a
margin over 30 seeds in-process (worst regret per pull 0.15 for UCB1 and
epsilon-greedy, 0.05 for Thompson, against 0.4 for a uniform arm; LinUCB's
greedy regret at most 0.06 of a uniform arm's).

Policy search perturbs random Gaussian directions, not one coordinate block per
update: with coordinates only about a third of the updates move state 0's
logits, each by a two-episode difference of returns 1 or about 900, and over
two nodes in random arrival order (one alone for up to 30,000 steps) P(right | 0)
ended below 0.95 on 2 of 60 seeds (0.73 after 18 updates), as it did over DDS.
With random directions every update moves every state, averaged over the pairs:
over seeds 0-29 of that two-node loop P(right | 0) >= 0.9989 after 50,000 steps
(the states past 0 are not asserted: one seed of 30 ended with a state left-leaning
after 17 updates, the long episodes a left-leaning state makes leave few updates).
"""

from __future__ import annotations

import re
import signal

import numpy as np
import pytest

from msg_bridge.contract import EnvInfo
from rl_agent.algorithms import ALGORITHMS
from rl_agent.policy_file import load_arrays, restore
from rl_agent.processes import wait_until
from rl_env_sim.envs import make_env
from rl_env_sim.envs.hallway import RIGHT

ENVS_PER_NODE = 8
NODES = ({'first_env_index': 0, 'seed': 11}, {'first_env_index': 1000, 'seed': 12})
MEANS = np.array([0.1, 0.3, 0.5, 0.7, 0.9])
PULLS = 300
"""Fewest pulls each env of each node must have made."""
SAVE_EVERY = 1000
"""Steps between the learner's checkpoints, whose log lines count its steps for the test."""
BOTH_HEARD = r'learning from envs \[\d+, \d+\), \[\d+, \d+\) now'
SAVED_AT = r'saved policy to .* at (\d+) steps'


def env_indices(node: dict) -> np.ndarray:
    return node['first_env_index'] + np.arange(ENVS_PER_NODE)


def train(launch, tmp_path, env: dict, learner: dict, steps_after: int) -> None:
    """Two env nodes and a learner until it has made ``steps_after`` steps since it heard both, then stopped (with
    SIGINT it saves its policy).

    Counted from hearing both, not from its start: the learner may hear the second node's latched env_info only
    at the next DDS heartbeat of its writer (about 3 s in Fast DDS), and how many steps one node makes alone
    meanwhile is the learner's speed. The first checkpoint after both were heard bounds the step count then.
    """
    for node in NODES:
        launch('env_sim', {**env, **node, 'num_envs': ENVS_PER_NODE}).wait_for('serving', timeout=30)
    process = launch('learner', {**learner, 'policy_path': str(tmp_path / 'policy'), 'checkpoint_every': SAVE_EVERY})
    heard = process.wait_for(BOTH_HEARD, timeout=60).end()

    def saves() -> list[int]:
        return [int(steps) for steps in re.findall(SAVED_AT, process.output()[heard:])]

    wait_until(lambda: len(saves()) > 1 and saves()[-1] - saves()[0] >= steps_after, 120,
               f'{steps_after} steps of the learner after it heard both env nodes')
    process.process.send_signal(signal.SIGINT)  # the learner's way to stop: it saves, then exits 0
    process.process.wait(timeout=30)
    print(process.output()[-2000:])
    assert process.process.returncode == 0 and 'Traceback' not in process.output(), process.output()


@pytest.mark.parametrize('algorithm', ['ucb1'])  # thompson, epsilon_greedy: same slots, in-process
def test_bandits_learn_every_env_of_both_nodes_in_its_own_row(launch, tmp_path, algorithm):
    env = {'env': 'bernoulli_bandit', 'max_episode_steps': 100_000,
           'env_options': f"'{{means: {MEANS.tolist()}}}'"}
    train(launch, tmp_path, env, {'algorithm': algorithm, 'seed': 3}, 2 * ENVS_PER_NODE * 3 * PULLS)
    arrays, _ = load_arrays(tmp_path / 'policy')
    order = np.argsort(arrays['env_index'])
    assert arrays['env_index'][order].tolist() == [*env_indices(NODES[0]), *env_indices(NODES[1])]
    counts = arrays['counts'][order].reshape(2, ENVS_PER_NODE, len(MEANS))
    for node, node_counts in zip(NODES, counts):
        pulls = node_counts.sum(axis=1)
        regret_per_pull = (node_counts * (MEANS.max() - MEANS)).sum() / pulls.sum()
        print(f'{algorithm}, envs from {node["first_env_index"]}: pulls per env {pulls.tolist()}, '
              f'regret per pull {regret_per_pull:.3f} (uniform 0.4)')
        assert (pulls == pulls[0]).all() and pulls[0] >= PULLS  # a node's envs pull together
        assert regret_per_pull < 0.2


def test_linucb_learns_each_contextual_env_of_both_nodes(launch, tmp_path):
    train(launch, tmp_path, {'env': 'contextual_bandit', 'max_episode_steps': 100_000},
          {'algorithm': 'linucb', 'seed': 3}, 2 * ENVS_PER_NODE * 3 * PULLS)
    info = EnvInfo('contextual_bandit', ENVS_PER_NODE, 5, num_actions=10)
    entry = ALGORITHMS['linucb']
    agent = entry.build(info, entry.config())
    restore(agent, tmp_path / 'policy', 'linucb')
    rng = np.random.default_rng(0)
    for node in NODES:
        truth = make_env('contextual_bandit', ENVS_PER_NODE)
        truth.reset(seed=node['seed'])  # the problems env_sim drew from its seed
        context = rng.standard_normal((ENVS_PER_NODE * 200, 5))
        row = np.repeat(np.arange(ENVS_PER_NODE), 200)
        values = np.einsum('nkd,nd->nk', truth.weights[row], context) + truth.bias[row]
        greedy = agent.act(context, explore=False, env_index=node['first_env_index'] + row)
        regret = (values.max(axis=1) - values[np.arange(len(row)), greedy]).mean()
        uniform = (values.max(axis=1) - values.mean(axis=1)).mean()
        print(f'linucb, envs from {node["first_env_index"]}: greedy regret {regret:.3f}, uniform {uniform:.3f}')
        assert regret < 0.3 * uniform


def test_policy_search_finite_differences_learn_from_both_nodes(launch, tmp_path):
    learner = {'algorithm': 'policy_search', 'estimator': 'finite_difference', 'directions': 'random',
               'learning_rate': 0.01, 'episodes_per_update': 2, 'perturbation': 0.5, 'gamma': 0.99, 'seed': 0}
    train(launch, tmp_path, {'env': 'hallway'}, learner, 50_000)  # the docstring's 50,000 steps, with both nodes
    arrays, metadata = load_arrays(tmp_path / 'policy')
    entry = ALGORITHMS['policy_search']
    agent = entry.build(EnvInfo('hallway', 2 * ENVS_PER_NODE, 1, num_actions=2, num_states=11), entry.config())
    agent.load_state(arrays)
    right = agent.probabilities(np.arange(11, dtype=np.float64)[:, None])[:, RIGHT]
    print(f'policy_search from two nodes: {metadata["updates"]} updates, P(right | s) = {right.round(3).tolist()}')
    assert metadata['updates'] > 10
    assert right[0] > 0.95
