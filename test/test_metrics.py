"""Metrics over real DDS: a recorded training run holds ``rl/metrics``, ``bag plot`` draws it, TensorBoard agrees.

The ground truth is independent of the learner: each episode's return summed
from the recorded step rows (each (env, episode, step) row once), in numpy
here, for the episodes that end in the bag. The learner's rows on
``rl/metrics`` (keyed by env and episode) and its TensorBoard event files, read
back by TensorBoard's own ``EventAccumulator``, must give exactly those
returns (as float32, TensorBoard's scalar type).
"""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest
from root_topics import METRICS_TOPIC
from step_rows import step_row, step_rows
from tensorboard.backend.event_processing.event_accumulator import TENSORS, EventAccumulator
from tensorboard.util.tensor_util import make_ndarray

from msg_bridge.bags import Reader, Writer, read_steps
from msg_bridge.bags.cli import main as bag_main
from msg_bridge.bags.plot import metrics_rows
from msg_bridge.bags.schema import encode_float64_multiarray
from msg_bridge.contract import METRICS_COLUMNS, METRICS_ROW_LABEL, metrics_columns_label, step_columns_label
from rl_agent.fitted_q_cli import main as fitted_q_main
from rl_agent.fitted_q_plot import FIT_TAGS
from rl_agent.metrics import EPISODE_TAGS

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def column(name: str) -> int:
    return METRICS_COLUMNS.index(name)


def returns_from_steps(path) -> tuple[dict[tuple[int, int], float], list[float]]:
    """Each ended episode's return by (env, episode), and the returns in the order the episodes ended."""
    steps = read_steps(path)
    seen: set[tuple[int, int, int]] = set()
    sums: dict[tuple[int, int], float] = {}
    ended: list[tuple[int, int, tuple[int, int]]] = []  # (log time, env, key) of each episode's last row
    for i in range(len(steps)):
        key = (int(steps.env_index[i]), int(steps.episode[i]))
        if (*key, int(steps.step[i])) in seen:
            continue
        seen.add((*key, int(steps.step[i])))
        sums[key] = sums.get(key, 0.0) + float(steps.reward[i])
        if steps.terminated[i] or steps.truncated[i]:
            ended.append((int(steps.log_time[i]), key[0], key))
    ended.sort()
    return {key: sums[key] for *_, key in ended}, [sums[key] for *_, key in ended]


def scalars(directory, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one tag, read by TensorBoard's own reader (every event kept)."""
    accumulator = EventAccumulator(str(directory), size_guidance={TENSORS: 0})
    accumulator.Reload()
    events = accumulator.Tensors(tag)
    return (np.array([event.step for event in events]),
            np.array([make_ndarray(event.tensor_proto) for event in events], dtype=np.float32))


def record_training(launch, tmp_path):
    """A bag and TensorBoard directory of a short q_learning run on hallway x4, recorded from its first step."""
    path, board = tmp_path / 'run', tmp_path / 'board'
    env_sim = launch('env_sim', {'env': 'hallway', 'num_envs': 4, 'seed': 3})
    env_sim.wait_for('serving', timeout=30)
    recorder = launch('recorder', {'output': str(path), 'discovery_period': 0.1})
    # env_sim sends its current step again to a reader it matched: heard, env_sim's writer knows the recorder
    # (its reader existing is not enough: a step sent before the writer matched it was lost to it under load)
    recorder.wait_for('first message on /rl/step', timeout=30)
    # env_sim held until the recorder hears the learner's metrics topic: unheld, the 2,000 steps were
    # over and the learner gone before a loaded recorder had discovered it (seen once in 14 min of suite)
    env_sim.process.send_signal(signal.SIGSTOP)
    try:
        learner = launch('learner', {'max_steps': 2_000, 'tensorboard_dir': str(board), 'exit_when_done': True})
        recorder.wait_for('subscribed to /rl/metrics', timeout=30)
    finally:
        env_sim.process.send_signal(signal.SIGCONT)
    learner.wait_for('training done after', timeout=60)
    learner.process.wait(timeout=30)
    assert learner.process.returncode == 0
    recorder.process.send_signal(signal.SIGTERM)
    recorder.process.wait(timeout=10)
    assert ' 0 dropped step rows' in recorder.output()
    return path, board


@pytest.mark.slow
def test_metrics_bag_and_tensorboard_give_the_step_rows_returns_and_bag_plot_draws_them(launch, tmp_path, capsys):
    path, board = record_training(launch, tmp_path)
    by_key, in_order = returns_from_steps(path)
    with Reader(path) as reader:
        rows = metrics_rows(reader)
        sizes = [value.layout.dim[0].size for _, value in reader.decoded([METRICS_TOPIC])]
    assert set(sizes) == {1}  # a message per finished episode, so a plot of data[2] shows every episode
    assert rows is not None and len(rows)  # the recorder subscribed while the learner still trained
    keys = [(int(env), int(episode)) for env, episode in rows[:, [column('env_index'), column('episode')]]]
    assert len(set(keys)) == len(keys)
    assert rows[:, column('episode_return')].tolist() == [by_key[key] for key in keys]
    lengths = rows[:, column('episode_length')]
    assert np.all(lengths >= 1) and np.all(np.diff(rows[:, column('env_steps')]) >= 0)
    assert np.all(rows[:, column('dropped')] == 0) and np.all(rows[:, column('gaps')] == 0)
    assert np.all((rows[:, column('epsilon')] >= 0) & (rows[:, column('epsilon')] <= 1))
    assert np.isfinite(rows[:, column('loss')]).all() and (rows[:, column('steps_per_second')] > 0).all()
    # TensorBoard holds every episode the learner finished; the bag's rows are the ones after the recorder joined
    steps, returns = scalars(board, EPISODE_TAGS['episode_return'])
    assert steps.tolist() == list(range(1, len(in_order) + 1))
    assert returns.tolist() == np.float32(in_order).tolist()
    assert returns[-len(rows):].tolist() == np.float32(rows[:, column('episode_return')]).tolist()
    _, tb_lengths = scalars(board, EPISODE_TAGS['episode_length'])
    assert tb_lengths[-len(rows):].tolist() == np.float32(lengths).tolist()

    png = tmp_path / 'curve.png'
    assert bag_main(['plot', str(path), '-o', str(png)]) == 0
    data = png.read_bytes()
    assert data.startswith(PNG_SIGNATURE) and 10_000 < len(data) < 1_000_000
    capsys.readouterr()
    png = tmp_path / 'from_steps.png'
    assert bag_main(['plot', str(path), '--topic', '/none', '-o', str(png)]) == 0  # no metrics: the step rows
    assert f'{len(in_order)} episodes from the rewards on /rl/step' in capsys.readouterr().out
    assert png.read_bytes().startswith(PNG_SIGNATURE)
    assert bag_main(['plot', str(path), '--topic', '/none', '--step-topic', '/rl/metrics', '-o', str(png)]) == 2
    error = capsys.readouterr().err
    assert error.count('\n') == 1 and 'error:' in error and 'Traceback' not in error
    assert bag_main(['plot', str(path), '--topic', '/none', '--step-topic', '/nowhere', '-o', str(png)]) == 2
    assert capsys.readouterr().err == f'error: {path}: nothing to plot: no rows on /none and no /nowhere topic\n'


def test_fitted_q_tensorboard_holds_the_losses_and_start_values_of_its_history(tmp_path):
    out, board = tmp_path / 'fit', tmp_path / 'board'
    arguments = ['train', 'bags/frozenlake_random', '--out', str(out), '--no-progress', '--iterations', '12',
                 '--episodes', '4', '--tensorboard', str(board)]
    assert fitted_q_main(arguments) == 0
    history = json.loads((out / 'policy.json').read_text())['history']
    for name, tag in FIT_TAGS.items():
        steps, values = scalars(board, tag)
        assert steps.tolist() == [record['iteration'] for record in history]
        assert values.tolist() == np.float32([record[name] for record in history]).tolist()
    start = [record['start_value'] for record in history]
    # Q_0 = 0 and the only reward is at the goal, 6 moves from the start: iteration 1 cannot see it at the
    # start, iteration 12 has backed it up there
    assert start[-1] > start[0] == 0
    assert (out / 'loss.png').read_bytes().startswith(PNG_SIGNATURE)


def metrics_bag(path, namespaces: dict[str, list[float]]):
    """A bag of one rl/metrics topic per namespace, one row per return (as a recorder in each writes it)."""
    with Writer(path) as writer:
        for namespace, returns in namespaces.items():
            topic = f'{namespace}/rl/metrics'
            writer.add_topic(topic, 'std_msgs/msg/Float64MultiArray')
            rows = np.zeros((len(returns), len(METRICS_COLUMNS)))
            rows[:, column('episode')] = np.arange(len(returns))
            rows[:, column('episode_return')] = returns
            writer.write(topic, encode_float64_multiarray(rows, metrics_columns_label(), METRICS_ROW_LABEL), 1_000)
    return path


def test_bag_plot_of_a_namespaced_recorders_bag_reads_its_one_metrics_topic(tmp_path, capsys):
    # a recorder in /robot1 records /robot1/rl/metrics: bag plot finds it without --topic, and asks for
    # --topic when the bag holds several robots' curves
    one = metrics_bag(tmp_path / 'robot1', {'/robot1': [1.0, 0.0, 1.0]})
    png = tmp_path / 'curve.png'
    assert bag_main(['plot', str(one), '-o', str(png)]) == 0
    assert capsys.readouterr().out == f'{png}: 3 episodes from /robot1/rl/metrics, last mean 0.6667\n'
    assert png.read_bytes().startswith(PNG_SIGNATURE)
    both = metrics_bag(tmp_path / 'both', {'/robot1': [1.0], '/robot2': [2.0]})
    assert bag_main(['plot', str(both), '-o', str(png)]) == 2
    assert capsys.readouterr().err == (f'error: {both}: several rl/metrics topics (/robot1/rl/metrics, '
                                       '/robot2/rl/metrics): choose one with --topic\n')
    assert bag_main(['plot', str(both), '--topic', '/robot2/rl/metrics', '-o', str(png)]) == 0
    assert '1 episodes from /robot2/rl/metrics, last mean 2' in capsys.readouterr().out
    steps = tmp_path / 'steps'  # no metrics: the step rows of the one namespaced step topic
    rows = step_rows(step_row(0, 0, 0), step_row(0, 0, 1, 1.0, action=0),
                     step_row(0, 0, 2, 2.0, action=1, terminated=True))
    with Writer(steps) as writer:
        writer.add_topic('/robot1/rl/step', 'std_msgs/msg/Float64MultiArray')
        writer.write('/robot1/rl/step', encode_float64_multiarray(rows, step_columns_label(1, 1)), 1_000)
    assert bag_main(['plot', str(steps), '-o', str(png)]) == 0
    assert '1 episodes from the rewards on /robot1/rl/step, last mean 3' in capsys.readouterr().out
