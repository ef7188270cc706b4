"""Propensities and provenance over real DDS: env_sim, the learner and the recorder in separate processes.

The ground truths are independent of the learner's code: in eval mode, the greedy policy's probabilities
recomputed here from the Q table this test saved (1 / the number of best actions, for a best action); in
train mode, with a fixed epsilon read back from ``rl/metrics``, that each probability is one epsilon-greedy
can give, and the importance-sampling identity E[1 / pi(a | s)] = |A| (which holds whatever the learner's Q,
ties included, so a probability published for the wrong action shows), within 5 standard errors. The bag
also holds the learner's description, on its topic and in metadata.yaml, which says whether the action rows
carry propensities (not Thompson sampling's while it trains: all NaN). Each recorded action row's exploration
rate is the one the learner acted with: the fixed epsilon ``rl/metrics`` reports, 0 in eval mode (greedy),
NaN for Thompson sampling (no epsilon), and, for a decaying epsilon, the linear schedule written out here at
the moves the recorded step rows had given the learner when it answered. Then env_sim takes an action row of
the layout before propensities, as a foreign controller sends it.
"""

from __future__ import annotations

import array
import json
import signal

import numpy as np
from root_topics import ACTION_TOPIC, STEP_TOPIC
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

from msg_bridge.bags import Reader, learner_infos, read_actions, read_steps, transitions
from msg_bridge.bags.plot import metrics_rows
from msg_bridge.codec import decode_step
from msg_bridge.contract import EXPLORATION, METRICS_COLUMNS, STEP, EnvInfo
from msg_bridge.provenance import CUSTOM_DATA_KEY
from msg_bridge.topics import stream_qos
from rl_agent.algorithms import build_agent, policy_metadata
from rl_agent.algorithms.q_learning import QLearningConfig
from rl_agent.policy_file import save_arrays

FROZEN = EnvInfo('FrozenLake-v1', 4, 1, num_states=16, num_actions=4)
EPSILON = 0.3


def record(launch, probe, tmp_path, learner_parameters: dict, until: str) -> tuple:
    """A bag of env_sim (FrozenLake x4) answered by a learner, recorded from its first action."""
    path = tmp_path / 'run'
    env_sim = launch('env_sim', {'env': 'FrozenLake-v1', 'num_envs': 4, 'seed': 3})
    env_sim.wait_for('serving', timeout=30)
    recorder = launch('recorder', {'output': str(path), 'discovery_period': 0.1})
    recorder.wait_for('subscribed to /rl/step', timeout=30)
    env_sim.process.send_signal(signal.SIGSTOP)  # no step answered before the recorder takes the actions
    try:
        learner = launch('learner', learner_parameters)
        for topic in ('/rl/action', '/rl/learner_info', '/rl/metrics'):
            recorder.wait_for(f'subscribed to {topic} ', timeout=30)
    finally:
        env_sim.process.send_signal(signal.SIGCONT)
    learner.wait_for(until, timeout=60)
    recorder.wait_for('in custom_data', timeout=10)
    # every step is in the bag before the SIGTERM (a loaded recorder was 33 steps behind): env_sim leaves once
    # the recorder acknowledged its last steps, and the recorder's in-order executor answers a call after them
    env_sim.interrupt(timeout=10)
    learner.interrupt(timeout=10)
    probe.call(Trigger, '/recorder/resume', Trigger.Request())
    recorder.process.send_signal(signal.SIGTERM)
    recorder.process.wait(timeout=10)
    return path, learner


def recorded_rates(path) -> tuple[np.ndarray, np.ndarray]:
    """The recorded action rows' exploration rates, and the moves the learner had been given when it sent each:
    the distinct step rows past a reset logged up to the step message each answers."""
    with Reader(path) as reader:
        answers = read_actions(reader, 1)
        steps = read_steps(reader)
    order = np.argsort(steps.log_time, kind='stable')
    keys, first = np.unique(steps.rows[order, :STEP + 1], axis=0, return_index=True)
    heard = steps.log_time[order][first]
    closing = np.sort(heard[keys[:, STEP] > 0])  # each closes one move
    heard_at = {tuple(key): time for key, time in zip(keys.tolist(), heard)}
    moves = np.searchsorted(closing, [heard_at[tuple(key)] for key in answers[:, :STEP + 1].tolist()], 'right')
    return answers[:, EXPLORATION], moves


def check_described(path, algorithm: str, mode: str, propensities: bool = True) -> dict:
    """The bag names one learner, on its topic and in metadata.yaml's custom_data alike."""
    described = learner_infos(path)
    assert len(described) == 1
    learner = described[0]
    assert learner['algorithm'] == algorithm and learner['mode'] == mode
    assert learner['propensities'] is propensities
    assert learner['code_version'].startswith('ros2_rl ')
    with Reader(path) as reader:
        assert json.loads(reader.metadata().custom_data[CUSTOM_DATA_KEY]) == described
    assert CUSTOM_DATA_KEY in (path / 'metadata.yaml').read_text()
    return learner


def test_eval_propensities_are_the_saved_greedy_policys_and_the_bag_names_the_learner(launch, probe, tmp_path):
    q_values = np.random.default_rng(11).integers(0, 3, size=(16, 4)).astype(np.float64)  # many ties
    agent = build_agent('q_learning', FROZEN, QLearningConfig())
    agent.q_values = q_values
    policy = tmp_path / 'greedy'
    save_arrays(policy, agent.state(), policy_metadata('q_learning', agent))
    path, _ = record(launch, probe, tmp_path, {'mode': 'eval', 'policy_path': str(policy), 'log_every': 40, 'seed': 9},
                     until=r'episodes=\d+ steps')
    moves = transitions(path)
    assert len(moves) > 100 and np.isfinite(moves.propensity).mean() >= 0.99
    known = np.isfinite(moves.propensity)
    best = q_values == q_values.max(axis=1, keepdims=True)
    state, action = moves.observation[:, 0].astype(int), moves.action[:, 0].astype(int)
    assert best[state, action].all()  # greedy: only best actions
    np.testing.assert_array_equal(moves.propensity[known], 1.0 / best.sum(axis=1)[state[known]])
    assert set(best.sum(axis=1)[state].tolist()) > {1}  # ties of several sizes were met
    rates, _ = recorded_rates(path)
    assert len(rates) > 100 and (rates == 0.0).all()  # serving the greedy policy: no exploration
    learner = check_described(path, 'q_learning', 'eval')
    assert learner['seed'] == 9 and learner['learner']['policy_path'] == str(policy)


def test_train_propensities_are_epsilon_greedys_with_the_metrics_epsilon(launch, probe, tmp_path):
    parameters = {'max_steps': 3000, 'exit_when_done': False, 'epsilon_start': EPSILON, 'epsilon_end': EPSILON,
                  'epsilon_decay_steps': 0, 'seed': 7}
    path, _ = record(launch, probe, tmp_path, parameters, until='training done after')
    with Reader(path) as reader:
        metrics = metrics_rows(reader)
    epsilon = set(metrics[:, METRICS_COLUMNS.index('epsilon')].tolist())
    assert epsilon == {EPSILON}
    moves = transitions(path)
    assert len(moves) >= 3000 and np.isfinite(moves.propensity).mean() >= 0.99
    propensity = moves.propensity[np.isfinite(moves.propensity)]
    possible = np.array([EPSILON / 4] + [EPSILON / 4 + (1 - EPSILON) / ties for ties in range(1, 5)])
    assert np.isclose(propensity[:, None], possible[None, :], rtol=0, atol=1e-12).any(axis=1).all()
    inverse = 1.0 / propensity
    assert abs(inverse.mean() - 4) <= 5 * inverse.std() / np.sqrt(len(inverse))
    rates, _ = recorded_rates(path)
    assert len(rates) >= 3000 and (rates == EPSILON).all()  # the metrics' epsilon, in every row
    learner = check_described(path, 'q_learning', 'train')
    assert learner['config']['epsilon_end'] == EPSILON and learner['seed'] == 7


def test_train_exploration_rates_follow_the_decaying_epsilon_schedule(launch, probe, tmp_path):
    start, end, decay = 1.0, 0.1, 1000
    parameters = {'max_steps': 1500, 'exit_when_done': False, 'epsilon_start': start, 'epsilon_end': end,
                  'epsilon_decay_steps': decay, 'seed': 4}
    path, _ = record(launch, probe, tmp_path, parameters, until='training done after')
    rates, moves = recorded_rates(path)
    assert len(rates) >= 1500 and moves.max() >= 1500 and moves.min() < 4  # from the first answer to the last
    np.testing.assert_allclose(rates, start + np.minimum(1.0, moves / decay) * (end - start), rtol=0, atol=1e-12)
    with Reader(path) as reader:
        metrics = metrics_rows(reader)
    logged = metrics[:, METRICS_COLUMNS.index('env_steps')]
    np.testing.assert_allclose(metrics[:, METRICS_COLUMNS.index('epsilon')],
                               start + np.minimum(1.0, logged / decay) * (end - start), rtol=0, atol=1e-12)


def test_thompson_sampling_training_says_it_gives_no_propensities_and_gives_none(launch, probe, tmp_path):
    path, _ = record(launch, probe, tmp_path, {'algorithm': 'thompson', 'max_steps': 400, 'exit_when_done': False,
                                        'seed': 5}, until='training done after')
    moves = transitions(path)
    assert len(moves) >= 400 and np.isnan(moves.propensity).all()  # a posterior draw's arm: no closed form
    assert np.isnan(recorded_rates(path)[0]).all()  # no epsilon to say
    check_described(path, 'thompson', 'train', propensities=False)


def test_env_sim_takes_an_action_row_of_the_layout_before_propensities(launch, probe):
    env = launch('env_sim', {'env': 'hallway', 'num_envs': 2})
    steps = []
    probe.node.create_subscription(Float64MultiArray, STEP_TOPIC, lambda m: steps.append(decode_step(m)),
                                   stream_qos())
    publisher = probe.node.create_publisher(Float64MultiArray, ACTION_TOPIC, stream_qos())
    probe.spin_until(lambda: steps and publisher.get_subscription_count() > 0, 10, 'the first step')
    first = steps[-1]
    old = Float64MultiArray()  # a foreign controller's message: no propensity column
    old.layout.dim = [MultiArrayDimension(label='env', size=2, stride=8),
                      MultiArrayDimension(label='env_index,episode,step,action[1]', size=4, stride=4)]
    old.data = array.array('d', [0, first.episode[0], 0, 1, 1, first.episode[1], 0, 1])
    publisher.publish(old)
    probe.spin_until(lambda: any((batch.step == 1).all() for batch in steps), 10, 'step 1 of both envs')
    moved = next(batch for batch in steps if (batch.step == 1).all())
    assert moved.observation[:, 0].tolist() == [1.0, 1.0] and moved.action[:, 0].tolist() == [1.0, 1.0]
    env.interrupt()
    assert 'dropped: nothing' in env.output()
