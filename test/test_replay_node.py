"""The replay_buffer node with env_sim and the learner as real processes, and what replay buys."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import rclpy
from node_processes import wait_until
from rclpy.experimental import EventsExecutor
from root_topics import ENV_INFO_TOPIC
from std_msgs.msg import String
from std_srvs.srv import Trigger
from test_replay_store import numbered

from msg_bridge.codec import ActionBatch, EnvInfo, encode_env_info, step_array
from msg_bridge.topics import latched_qos
from msg_bridge.transitions import TransitionBuilder
from rl_agent.algorithms.planning import greedy
from rl_agent.algorithms.q_learning import QLearning, QLearningConfig
from rl_agent.policy_file import load_arrays
from rl_agent.replay_client import ReplayClient
from rl_agent.replay_store import ReplayStore
from rl_env_sim.envs import make_env
from rl_env_sim.envs.hallway import RIGHT
from rl_env_sim.session import EnvSession

# the topics as the nodes here, all at the root, name them (/rl/step)

GAMMA, SEED, NUM_ENVS = 0.99, 3, 16
BUDGET = 960  # env steps: enough for replay, too few without (see the in-process test)
TRAINED = r'training done after (\d+) steps'
PERSISTED = r'persisted (\d+) transitions \(adds=(\d+)\)'


def optimal(q_values: np.ndarray) -> bool:
    """The hallway's optimal policy: right in every state before the goal."""
    return bool((greedy(q_values)[:-1] == RIGHT).all())


def steps_to_optimal(replay_updates: int, limit: int = 5000) -> int | None:
    """Env steps until the greedy policy is optimal, learner and env in-process as the nodes run them."""
    session = EnvSession(make_env('hallway', NUM_ENVS), SEED)
    agent = QLearning(11, 2, QLearningConfig(gamma=GAMMA, seed=SEED))
    store, builder = ReplayStore(1000, 1, seed=SEED), TransitionBuilder(1)
    batch = session.reset()
    while agent.steps < limit:
        transitions, _ = builder.add(step_array(batch))
        agent.update(transitions)
        store.add(transitions)
        for _ in range(replay_updates if len(store) else 0):
            steps = agent.steps
            agent.update(store.sample(32))
            agent.steps = steps
        if optimal(agent.q_values):
            return agent.steps
        actions = agent.act(batch.observation)[:, None]
        batch = session.offer(ActionBatch(batch.env_index, batch.episode, batch.step, actions))
    return None


def test_replay_in_process_reaches_the_hallway_optimum_in_fewer_steps():
    without, with_replay = steps_to_optimal(0), steps_to_optimal(4)
    print(f'in-process, hallway x{NUM_ENVS}: optimal after {without} env steps without replay, '
          f'{with_replay} with 4 replayed batches of 32 per step')
    assert with_replay < BUDGET < without


def train(launch, tmp_path, name: str, replay: bool) -> tuple[np.ndarray, str]:
    replay_node = launch('replay_buffer', {'capacity': 1000, 'seed': SEED}) if replay else None
    env_node = launch('env_sim', {'env': 'hallway', 'num_envs': NUM_ENVS, 'seed': SEED, 'resend_period': 0.2})
    if replay_node is not None:  # the replay node sees the first step before learning starts
        replay_node.wait_for('storing transitions', timeout=30)
    learner = launch('learner', {
        'policy_path': str(tmp_path / name), 'max_steps': BUDGET, 'gamma': GAMMA, 'seed': SEED,
        'replay': replay, 'replay_updates': 4, 'replay_batch_size': 32, 'replay_wait': 0.1,
    })
    learner.wait_for(TRAINED, timeout=60)
    learner.interrupt(timeout=3.0)
    env_node.interrupt(timeout=3.0)
    arrays, metadata = load_arrays(tmp_path / name)
    return arrays['q_values'], learner.output()


@pytest.mark.slow
def test_replay_three_processes_reach_the_hallway_optimum_in_fewer_env_steps(launch, tmp_path):
    plain, _ = train(launch, tmp_path, 'plain', replay=False)
    replayed, output = train(launch, tmp_path, 'replayed', replay=True)
    learned = re.search(r'replay: learned from (\d+) of (\d+) requested', output)
    right = [int((greedy(q)[:-1] == RIGHT).sum()) for q in (plain, replayed)]
    print(f'over ROS after {BUDGET} env steps: {right[0]}/10 states optimal without replay, '
          f'{right[1]}/10 with replay ({learned.group(1)} of {learned.group(2)} batches learned from)')
    assert optimal(replayed) and not optimal(plain)
    assert int(learned.group(1)) >= BUDGET // NUM_ENVS  # about K per step message, at least one


@pytest.mark.slow
def test_replay_kill_9_and_restart_keeps_what_was_persisted(launch, tmp_path):
    path = tmp_path / 'replay.npz'
    parameters = {'capacity': 500, 'persist_path': str(path), 'persist_every': 200}
    replay = launch('replay_buffer', parameters)
    replay.wait_for('ready', timeout=30)
    launch('env_sim', {'env': 'hallway', 'num_envs': NUM_ENVS, 'resend_period': 0.2})
    launch('learner', {'max_steps': 1_000_000})
    wait_until(lambda: len(re.findall(PERSISTED, replay.output())) >= 3, 30, 'three writes of the replay file')
    replay.process.kill()
    replay.process.wait(timeout=5)
    writes = [(int(size), int(adds)) for size, adds in re.findall(PERSISTED, replay.output())]
    steps = np.diff([adds for _, adds in writes])
    assert ((steps >= 200) & (steps < 200 + NUM_ENVS)).all(), writes  # every persist_every, to the message
    size, adds = writes[-1]
    saved = ReplayStore(500, 1)
    saved.load(path)
    assert saved.adds >= adds and len(saved) >= size  # the last logged write, or a newer complete one
    restarted = launch('replay_buffer', parameters)
    assert int(restarted.wait_for(r'loaded (\d+) transitions', timeout=30).group(1)) == len(saved)
    restarted.wait_for(PERSISTED, timeout=30)
    again = ReplayStore(500, 1)
    again.load(path)
    assert again.adds > saved.adds and again.drops >= saved.drops  # counters go on from the file
    restarted.interrupt(timeout=3.0)
    final = ReplayStore(500, 1)
    final.load(path)
    stopped = re.search(r'stopping: capacity 500, size=\d+ adds=(\d+)', restarted.output())
    assert final.adds == int(stopped.group(1))  # written once more on shutdown
    print(f'killed after {saved.adds} persisted adds; restarted with {len(saved)} transitions, '
          f'then {again.adds} adds')


def test_replay_node_refuses_a_bad_parameter_in_one_line(launch):
    node = launch('replay_buffer', {'capacity': 0})
    node.process.wait(timeout=20)
    assert node.process.returncode == 2
    assert 'capacity' in node.output() and 'Traceback' not in node.output()


def spin_until(executor, condition, timeout: float, what: str) -> None:
    wait_until(lambda: executor.spin_once(timeout_sec=0.05) or condition(), timeout, what, poll=0.0)


NUMBERED = EnvInfo('numbered', num_envs=3, observation_size=4, num_actions=2)
"""The env ``numbered`` transitions fit: env index serial % 3, action serial % 2, obs[4] of any value."""


def test_replay_node_serves_stored_transitions_to_the_client_that_asked(launch, ros_env, tmp_path, monkeypatch):
    path = tmp_path / 'replay.npz'
    stored = ReplayStore(50, 4)
    stored.add(numbered(0, 50))
    stored.save(path)
    replay = launch('replay_buffer', {'capacity': 50, 'persist_path': str(path)})
    replay.wait_for('50 transitions read from', 30)
    for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION'):
        monkeypatch.setenv(name, ros_env[name])
    rclpy.init()
    try:
        node = rclpy.create_node('replay_test_client')
        executor = EventsExecutor()
        executor.add_node(node)
        node.create_publisher(String, ENV_INFO_TOPIC, latched_qos()).publish(encode_env_info(NUMBERED))
        replay.wait_for('loaded 50 transitions', 30)  # only once the env is known, and checked against it
        big, small = [], []
        clients = (ReplayClient(node, big.append, batch_size=64, info=NUMBERED),
                   ReplayClient(node, small.append, batch_size=8, info=NUMBERED))
        spin_until(executor, lambda: all(client.connected for client in clients), 20, 'the replay node')

        def four_came() -> bool:  # asked again as the learner does: the first answers may precede the match
            clients[0].request(3 - len(big) - len(clients[0].pending))
            clients[1].request(1 - len(small) - len(clients[1].pending))
            return len(big) >= 3 and len(small) >= 1

        spin_until(executor, four_came, 20, 'four replies')
        assert [len(batch) for batch in big[:3]] == [64, 64, 64] and len(small[0]) == 8
        for batch in big + small:  # every row is one stored transition, whole
            serial = batch.reward
            assert ((serial >= 0) & (serial < 50) & (serial == np.floor(serial))).all()
            np.testing.assert_array_equal(batch.observation, np.repeat(serial[:, None], 4, axis=1))
            np.testing.assert_array_equal(batch.next_observation, batch.observation + 0.5)
            np.testing.assert_array_equal(batch.terminated, serial % 5 == 0)
            np.testing.assert_array_equal(batch.truncated, serial % 7 == 0)
        stats_client = node.create_client(Trigger, '/replay_buffer/stats')
        spin_until(executor, stats_client.service_is_ready, 20, 'the stats service')
        future = stats_client.call_async(Trigger.Request())
        spin_until(executor, future.done, 10, 'the stats reply')
        stats = json.loads(future.result().message)
        assert stats['size'] == 50 and stats['samples'] == 3 * 64 + 8 and stats['requests'] == 4
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


@pytest.mark.slow
def test_replay_node_ignores_steps_of_other_widths_than_its_file(launch, tmp_path):
    path = tmp_path / 'replay.npz'
    stored = ReplayStore(50, 4)
    stored.add(numbered(0, 50))
    stored.save(path)
    replay = launch('replay_buffer', {'capacity': 50, 'persist_path': str(path)})
    replay.wait_for('50 transitions read from', timeout=30)
    launch('env_sim', {'env': 'hallway', 'num_envs': 2})  # obs[1], the file holds obs[4]
    replay.wait_for(r'holds obs\[4\] action\[1\], this store has obs\[1\] action\[1\]: steps ignored', timeout=30)
    replay.interrupt(timeout=3.0)
    again = ReplayStore(50, 4)
    again.load(path)
    np.testing.assert_array_equal(again.contents().reward, stored.contents().reward)
