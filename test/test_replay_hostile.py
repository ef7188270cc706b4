"""The replay_buffer node against a hostile network and a careless operator, as real processes over DDS.

Poisoned steps are counted by kind and never stored nor persisted while a replaying learner still learns
FrozenLake; a request flood is capped per client; env indices near 2**52 cost no memory; a corrupt replay
file or an unwritable persist_path is one line and exit 2; a full disk while persisting is one error line,
the old file stays whole and the node keeps serving. The request limiter is unit-tested with an injected clock.
"""

from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest
from disks import fill, tmpfs
from root_topics import ENV_INFO_TOPIC, REPLAY_BATCH_TOPIC, REPLAY_REQUEST_TOPIC, STEP_TOPIC
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
from test_closed_loop import GAMMA, TRAINED, exact_values
from test_replay_files import FROZEN_LAKE, lake

from msg_bridge.codec import (
    BatchRequest,
    EnvInfo,
    ReplayBatch,
    StepBatch,
    decode_replay_batch,
    encode_batch_request,
    encode_env_info,
    encode_replay_batch,
    encode_step,
)
from msg_bridge.contract import REPLAY_BATCH_COLUMNS
from msg_bridge.topics import latched_qos, stream_qos
from rl_agent.policy_file import load_arrays
from rl_agent.replay_client import MAX_BATCH_BYTES, MAX_BATCH_SIZE, ReplayClient, max_batch_size
from rl_agent.replay_store import ReplayStore
from rl_agent.request_limiter import OVER_RATE, TOO_MANY_CLIENTS, RequestLimiter

POISON_EPISODE = 1  # env_sim's episode ids start at its start time in microseconds: never this one


def step(env: float, episode: float, index: float, action: float, observation,
         reward: float = 0.0) -> Float64MultiArray:
    observation = np.atleast_2d(np.asarray(observation, dtype=np.float64))
    return encode_step(StepBatch(np.array([env]), np.array([episode]), np.array([index]), np.array([reward]),
                                 np.array([False]), np.array([False]), np.array([[action]]), observation))


def stats(probe) -> dict:
    return json.loads(probe.call(Trigger, '/replay_buffer/stats', Trigger.Request()).message)


def publishers(probe, depth: int = 100, step_readers: int = 1) -> dict:
    """The probe's publishers, once ``step_readers`` nodes read its steps and the replay node its requests."""
    node = probe.node
    made = {'step': node.create_publisher(Float64MultiArray, STEP_TOPIC, stream_qos(depth)),
            'request': node.create_publisher(Float64MultiArray, REPLAY_REQUEST_TOPIC, stream_qos(depth)),
            'batch': node.create_publisher(Float64MultiArray, REPLAY_BATCH_TOPIC, stream_qos(depth)),
            'info': node.create_publisher(String, ENV_INFO_TOPIC, latched_qos())}
    probe.spin_until(lambda: made['step'].get_subscription_count() >= step_readers
                     and made['request'].get_subscription_count(), 20, 'the nodes to subscribe')
    return made


def test_request_limiter_gives_a_burst_then_the_rate_to_each_client():
    limiter = RequestLimiter(rate=10.0, burst=5)
    answered = [limiter.refusal(1, 0.0) is None for _ in range(8)]
    assert answered == [True] * 5 + [False] * 3
    assert limiter.refusal(1, 0.0) == OVER_RATE
    assert limiter.refusal(2, 0.0) is None  # another client has its own bucket
    assert [limiter.refusal(1, 0.25) is None for _ in range(3)] == [True, True, False]  # 2.5 tokens back
    assert sum(limiter.refusal(1, 10.0) is None for _ in range(100)) == 5  # saved up to the burst, no more


def test_request_limiter_bounds_clients_with_fresh_ids_and_forgets_refilled_ones():
    limiter = RequestLimiter(rate=10.0, burst=5, max_clients=4)
    assert [limiter.refusal(client, 0.0) for client in range(6)] == [None] * 4 + [TOO_MANY_CLIENTS] * 2
    assert limiter.refusal(9, 0.05) == TOO_MANY_CLIENTS  # nobody has refilled yet
    assert limiter.refusal(9, 0.1) is None and len(limiter.buckets) == 1  # all four refilled: forgotten
    answered = 0
    for tick in range(1000):  # a fresh id per request, 1000 requests in one second
        answered += limiter.refusal(100 + tick, tick / 1000) is None
    assert answered <= 4 * (5 + 10 * 1.0)  # max_clients * (burst + rate * T): the slots act as buckets


@pytest.mark.slow
def test_replay_poison_steps_are_counted_not_stored_nor_persisted_and_the_learner_still_learns(launch, probe,
                                                                                              tmp_path):
    path = tmp_path / 'replay.npz'
    launch('env_sim', {'env': 'FrozenLake-v1', 'num_envs': 64, 'resend_period': 0.2})
    replay = launch('replay_buffer', {'persist_path': str(path), 'persist_every': 500})
    replay.wait_for('storing transitions', timeout=30)
    learner = launch('learner', {
        'policy_path': str(tmp_path / 'policy'), 'max_steps': 200_000, 'epsilon_decay_steps': 50_000,
        'gamma': GAMMA, 'replay': True, 'replay_updates': 1, 'log_every': 100,
        'alpha': 0.02, 'replay_batch_size': 128,  # with replay, alpha 0.05 misses 95% on some seeds: see
        # test_fuzz_nodes and bench/fuzz_step_size.py (this setting: min 0.980 of optimal over seeds 0-39)
        'replay_wait': 0.1,  # paced, as that bench assumes: each step's mini-batch learned before the next
    })
    learner.wait_for(r'steps=[1-9]\d{4} ', timeout=120)
    topics = publishers(probe, step_readers=2)  # the replay node and the learner
    poison = {  # each would pair with the reset row before it into a stored transition, were it not refused
        'action out of range': step(0, POISON_EPISODE, 1, 7.0, [[1.0]]),
        'obs outside the space': step(0, POISON_EPISODE, 1, 1.0, [[16.0]]),
        'layout differs from env_info': step(0, POISON_EPISODE, 1, 1.0, [[1.0, 2.0]]),
        'env_index out of range': step(2**52, POISON_EPISODE, 1, 1.0, [[1.0]]),
        'env_index invalid': step(np.nan, POISON_EPISODE, 1, 1.0, [[1.0]]),
    }
    for _ in range(3):
        topics['step'].publish(step(0, POISON_EPISODE, 0, np.nan, [[0.0]]))
        for msg in poison.values():
            topics['step'].publish(msg)
        topics['step'].publish(step(0, POISON_EPISODE, 1, 1.0, [[2.5]]))  # not a state either
    probe.spin_until(lambda: all(f'{kind} on /rl/step' in stats(probe)['dropped'] for kind in poison), 20,
                     'the replay node to count every kind')
    dropped = stats(probe)['dropped']
    assert dropped['obs outside the space on /rl/step'] == 6 and dropped['action out of range on /rl/step'] == 3
    bad_batch = lake(4)
    bad_batch.action[2] = 9.0
    probe.spin_until(lambda: topics['batch'].get_subscription_count(), 10, 'the learner to read replay batches')
    topics['batch'].publish(encode_replay_batch(ReplayBatch(1, 1, bad_batch, np.arange(4), np.ones(4))))
    learner.wait_for(r'dropped a replay batch: replay batch message: action in row 2 is \[9.0\]', timeout=20)

    learner.wait_for(TRAINED, timeout=180)
    replay.interrupt(timeout=5.0)
    assert replay.process.returncode == 0 and 'Traceback' not in replay.output()
    saved = ReplayStore(1000, 1)
    assert not saved.load(path, FROZEN_LAKE).counts  # nothing in the persisted window is outside the env
    contents = saved.contents()
    assert len(saved) == 1000 and not (contents.episode == POISON_EPISODE).any()
    arrays, _ = load_arrays(tmp_path / 'policy')
    learned, optimal = exact_values('FrozenLake-v1', arrays['q_values'])
    print(f'with poison on the step and batch topics: learned {learned:.4f} of optimal {optimal:.4f}; {dropped}')
    assert learned >= 0.95 * optimal


def test_replay_request_flood_of_one_client_is_capped_and_others_are_still_served(launch, probe):
    rate, burst, flood = 20.0, 10, 400
    replay = launch('replay_buffer', {'capacity': 50, 'request_rate': rate, 'request_burst': burst,
                                      'qos_depth': 1000})
    topics = publishers(probe, depth=1000)
    topics['info'].publish(encode_env_info(FROZEN_LAKE))
    replay.wait_for('storing transitions', timeout=20)
    for index, state in enumerate([0.0, 4.0, 8.0]):  # two transitions of env 3
        topics['step'].publish(step(3, 7, index, np.nan if index == 0 else 1.0, [[state]]))
    probe.spin_until(lambda: stats(probe).get('size') == 2, 10, 'two stored transitions')
    replies: list[tuple[int, int]] = []  # (client, rows) of each reply
    listener = probe.node.create_subscription(Float64MultiArray, REPLAY_BATCH_TOPIC, lambda msg: replies.append(
        (decode_replay_batch(msg, FROZEN_LAKE).client, len(decode_replay_batch(msg, FROZEN_LAKE)))), stream_qos(1000))
    probe.spin_until(lambda: listener.get_publisher_count(), 10, 'the replay node to answer to the probe')

    # An answer heard means the node's writer has matched the listener too: matching is not symmetric in time,
    # and under load the first answers of the flood went to a listener the node did not know yet.
    for asked in range(40):
        topics['request'].publish(encode_batch_request(BatchRequest(9, asked, 1)))
        try:
            probe.spin_until(lambda: any(client == 9 for client, _ in replies), 0.5, 'a warm-up answer')
            break
        except TimeoutError:
            continue
    else:
        pytest.fail('no answer to 40 warm-up requests of another client')
    warm_ups = stats(probe)['requests']  # a later warm-up may still count: hence >= below

    def flood_answers() -> int:
        return sum(client == 7 for client, _ in replies)

    started = time.monotonic()
    for request in range(flood):
        topics['request'].publish(encode_batch_request(BatchRequest(7, request, 4)))
    cap = max_batch_size(FROZEN_LAKE)
    assert cap == MAX_BATCH_BYTES // (8 * (len(REPLAY_BATCH_COLUMNS) + 3)) < MAX_BATCH_SIZE  # action, obs, next_obs
    topics['request'].publish(encode_batch_request(BatchRequest(7, flood, cap + 1)))
    probe.spin_until(lambda: stats(probe)['requests'] >= warm_ups + flood, 20, 'the node to take every request')
    elapsed = time.monotonic() - started
    probe.spin_until(lambda: 'batch_size invalid on /rl/replay/request' in stats(probe)['dropped'], 10,
                     'the oversized request, sent last')
    counts = stats(probe)
    refused = counts['dropped'][f'{OVER_RATE} on /rl/replay/request']
    probe.spin_until(lambda: flood_answers() == flood - refused, 10, 'the answers to the flood')
    print(f'{flood} requests of one client in {elapsed:.2f} s: {flood_answers()} answered, {refused} refused')
    assert flood_answers() <= burst + rate * elapsed  # the node answered within its own, shorter window
    assert counts['dropped']['batch_size invalid on /rl/replay/request'] == 1
    honest = []
    client = ReplayClient(probe.node, honest.append, batch_size=8, info=FROZEN_LAKE)
    probe.spin_until(lambda: client.connected, 10, 'the honest client to connect')

    def five_came() -> bool:  # asked again as the learner does: the first answers may precede the match
        client.request(5 - len(honest) - len(client.pending))
        return len(honest) >= 5

    probe.spin_until(five_came, 20, 'five answers to a client of its own')
    topics['request'].publish(encode_batch_request(BatchRequest(8, 0, cap)))  # the largest batch there is
    probe.spin_until(lambda: (8, cap) in replies, 10, f'a batch of {cap} rows')


def vm_peak_mb(pid: int) -> float:
    """The process's peak resident memory (VmHWM), MiB."""
    with open(f'/proc/{pid}/status') as status:
        return int(re.search(r'VmHWM:\s+(\d+) kB', status.read()).group(1)) / 1024


def test_replay_env_indices_near_2_52_cost_nothing_and_outside_ones_are_dropped(launch, probe):
    first = 2**52
    info = EnvInfo('hallway', num_envs=2, observation_size=1, first_env_index=first, num_actions=2, num_states=11)
    replay = launch('replay_buffer', {'capacity': 100})
    topics = publishers(probe)
    topics['info'].publish(encode_env_info(info))
    replay.wait_for('storing transitions', timeout=20)
    for env in (first, first + 1):
        topics['step'].publish(step(env, 5, 0, np.nan, [[0.0]]))
        topics['step'].publish(step(env, 5, 1, 1.0, [[1.0]], reward=float(env - first)))
    topics['step'].publish(step(first + 2, 5, 1, 1.0, [[1.0]]))  # one past the announced range
    topics['step'].publish(step(0, 5, 1, 1.0, [[1.0]]))
    probe.spin_until(lambda: stats(probe).get('size') == 2, 10, 'the two transitions of envs 2**52 and 2**52 + 1')
    probe.spin_until(lambda: stats(probe)['dropped'].get('env_index out of range on /rl/step') == 2, 10,
                     'the two steps outside the range')
    topics['info'].publish(encode_env_info(EnvInfo(**{**info.__dict__, 'first_env_index': 0})))  # a second node
    replay.wait_for(rf'storing envs \[{first}, {first + 2}\), \[0, 2\) of', timeout=10)
    for index in (0, 1):
        topics['step'].publish(step(0, 5, index, np.nan if index == 0 else 1.0, [[float(index)]]))
    probe.spin_until(lambda: stats(probe).get('size') == 3, 10, 'a transition of env 0 of the second node')
    peak = vm_peak_mb(replay.process.pid)
    print(f'replay_buffer with env indices 2**52 and 2**52 + 1: peak {peak:.0f} MB')
    assert replay.process.poll() is None and peak < 400


def test_replay_env_too_wide_for_the_capacity_is_not_stored_from_and_the_next_env_is(launch, probe):
    replay = launch('replay_buffer', {'capacity': 1000})
    topics = publishers(probe)
    probe.spin_until(lambda: topics['info'].get_subscription_count(), 10, 'the replay node to read env_info')
    wide = EnvInfo('wide', num_envs=1, observation_size=1 << 20)  # 1000 slots of 16 MiB
    topics['info'].publish(encode_env_info(wide))
    replay.wait_for(r'ignored an env description: capacity 1000 of obs\[1048576\] action\[1\] would take '
                    r'15.6 GiB, more than 8', timeout=10)
    topics['info'].publish(encode_env_info(FROZEN_LAKE))
    replay.wait_for(r"storing transitions with obs\[1\] action\[1\] of 'FrozenLake-v1'", timeout=10)
    assert stats(probe)['dropped'] == {'store too large on /rl/env_info': 1}
    assert vm_peak_mb(replay.process.pid) < 400


def test_replay_node_loads_a_poisoned_file_without_its_rows_outside_the_env(launch, probe, tmp_path):
    moves = lake(20)
    moves.action[[2, 5, 11]] = 7.0
    moves.next_observation[[7, 13]] = 99.0
    poisoned = ReplayStore(20, 1)
    poisoned.add(moves)  # as main stored and persisted them
    path = poisoned.save(tmp_path / 'replay.npz')
    replay = launch('replay_buffer', {'capacity': 20, 'persist_path': str(path)})
    replay.wait_for('20 transitions read from', timeout=20)
    topics = publishers(probe)
    topics['info'].publish(encode_env_info(FROZEN_LAKE))
    line = replay.wait_for(r'left out 5 of 20 rows of (\S+) outside the env '
                           r'\(3 action out of range, 2 next_obs outside the space\); first: .*', timeout=20)
    assert line.group(1) == str(path) and 'action in row 2 is [7.0]' in line.group(0)
    replay.wait_for('loaded 15 transitions', timeout=5)
    batches = []
    client = ReplayClient(probe.node, batches.append, batch_size=64, info=FROZEN_LAKE)
    probe.spin_until(lambda: client.connected, 10, 'the replay node')
    # as the learner does: ask again for what is not answered, since a request unanswered within the client's
    # timeout is forgotten (under load the first ones may reach a replay node still matching its subscription)
    def asked_until_four_came() -> bool:
        client.request(4 - len(batches) - len(client.pending))
        return len(batches) >= 4

    probe.spin_until(asked_until_four_came, 30, 'four batches, each checked against the env by the client')
    good = set(np.flatnonzero(~np.isin(np.arange(20), [2, 5, 7, 11, 13])).tolist())
    assert set(np.concatenate([batch.reward for batch in batches]).astype(int).tolist()) <= good
    replay.interrupt(timeout=5.0)
    again = ReplayStore(20, 1)
    assert not again.load(path, FROZEN_LAKE).counts and len(again) == 15  # the cleaned window replaced the file


@pytest.mark.parametrize('damage', ['truncated', 'nan reward'])
def test_replay_node_refuses_a_corrupt_replay_file_in_one_line(launch, tmp_path, damage):
    store = ReplayStore(20, 1)
    store.add(lake(20))
    path = store.save(tmp_path / 'replay.npz', FROZEN_LAKE)
    if damage == 'truncated':
        path.write_bytes(path.read_bytes()[:700])
    else:
        store.columns['reward'][4] = np.nan
        store.save(path)
    before = path.read_bytes()
    node = launch('replay_buffer', {'capacity': 20, 'persist_path': str(path)})
    node.process.wait(timeout=20)
    output = node.output()
    assert node.process.returncode == 2 and 'Traceback' not in output
    errors = [line for line in output.splitlines() if line.startswith('error:')]
    assert len(errors) == 1 and str(path) in errors[0], output
    assert path.read_bytes() == before  # a file the node refused is never overwritten


def test_replay_node_refuses_an_unwritable_persist_path_in_one_line(launch, tmp_path):
    (tmp_path / 'not_a_directory').write_text('')
    node = launch('replay_buffer', {'persist_path': str(tmp_path / 'not_a_directory' / 'replay.npz')})
    node.process.wait(timeout=20)
    output = node.output()
    assert node.process.returncode == 2 and 'Traceback' not in output
    assert re.search(r'^error: persist_path: cannot write .*not_a_directory', output, re.MULTILINE), output


@pytest.fixture
def small_disk(tmp_path):
    """A real 512 KiB tmpfs, so a write meets ENOSPC from the kernel."""
    with tmpfs(tmp_path / 'disk', '512k') as path:
        yield path


PERSISTED = r'persisted (\d+) transitions \(adds=(\d+)\)'


@pytest.mark.slow
def test_replay_persist_on_a_full_disk_is_one_error_keeps_the_old_file_and_serving(launch, probe, small_disk):
    path = small_disk / 'replay.npz'
    replay = launch('replay_buffer', {'capacity': 1000, 'persist_path': str(path), 'persist_every': 200})
    replay.wait_for('ready', timeout=30)
    launch('env_sim', {'env': 'hallway', 'num_envs': 16, 'resend_period': 0.2})
    launch('learner', {'max_steps': 1_000_000})
    replay.wait_for(PERSISTED, timeout=30)
    fill(small_disk)
    replay.wait_for(r'persist_path: writing \S+ failed: No space left on device \(ENOSPC\): the disk is full',
                    timeout=30)
    info = EnvInfo('hallway', num_envs=16, observation_size=1, num_actions=2, num_states=11)
    before = ReplayStore(1000, 1)
    before.load(path, info)  # the file of the last good persist, whole
    logged = [int(adds) for _, adds in re.findall(PERSISTED, replay.output())]
    assert before.adds == logged[-1]
    served = []
    client = ReplayClient(probe.node, served.append, batch_size=16, info=info)
    probe.spin_until(lambda: client.connected, 10, 'the replay node')

    def three_came() -> bool:  # asked again as the learner does: the first answers may precede the match
        client.request(3 - len(served) - len(client.pending))
        return len(served) >= 3

    probe.spin_until(three_came, 20, 'answers from a node whose disk is full')
    (small_disk / 'filler').unlink()
    replay.wait_for(r'persisted again after (\d+) failed writes', timeout=30)
    replay.interrupt(timeout=5.0)
    output = replay.output()
    assert output.count('No space left on device') == 1 and 'Traceback' not in output
    after = ReplayStore(1000, 1)
    after.load(path, info)
    assert after.adds > before.adds
