"""Faults during training: kill -9 and restart of the env and the learner, and training still succeeds."""

from __future__ import annotations

import re
import signal

import pytest
from test_closed_loop import GAMMA, TRAINED, exact_values

from msg_bridge.bags import read_steps
from rl_agent.policy_file import load_arrays
from rl_agent.processes import wait_until

ENV = {'env': 'FrozenLake-v1', 'num_envs': 64, 'resend_period': 0.2}
TRAINING_ENV = {**ENV, 'num_envs': 256}
# A kill makes the run depend on timing, so each run is in effect a fresh seed of the training, and
# the test holds only as often as seeds of the undisturbed training reach 95% (over the nodes an
# undisturbed run gives the in-process seed's Q-values bit for bit, resent steps included; the kills
# change the draw, not the odds). 64 envs, 200,000 steps and alpha 0.05 missed 95% on 4 of seeds
# 0-199 in-process (bench/fault_training.py), and once in CI, with 0.866 of optimal: RIGHT greedy at
# state 14, where Q* is 0.863 for DOWN and 0.821 for RIGHT, and RIGHT, tried only when exploring, is
# learned from single samples whose noise at alpha 0.05 crosses that gap. 4x the envs and steps (the
# same 3,125 step messages, the same wall time), a quarter of alpha and a 4x longer epsilon decay
# cut that noise by a third (sd 0.028 -> 0.018): 1 miss in seeds 0-199 (seed 77, state 14 again).


@pytest.mark.slow
def test_kill_9_of_env_and_learner_mid_training_still_reaches_95_percent(launch, tmp_path):
    learner_parameters = {
        'policy_path': str(tmp_path / 'policy'), 'max_steps': 800_000, 'epsilon_decay_steps': 200_000,
        'gamma': GAMMA, 'checkpoint_every': 80_000, 'log_every': 100, 'alpha': 0.0125,
    }
    env = launch('env_sim', TRAINING_ENV)
    learner = launch('learner', learner_parameters)
    learner.wait_for(r'saved policy to \S+ at ([89]\d{4}|[1-9]\d{5}) steps', timeout=120)  # >= 80,000

    env.process.send_signal(signal.SIGKILL)
    env.process.wait(timeout=5)
    launch('env_sim', {**TRAINING_ENV, 'seed': 1})  # a new env node: new episodes, same env indices
    learner.wait_for(r'saved policy to \S+ at (2[4-9]\d{4}|[3-9]\d{5}) steps', timeout=120)  # >= 240,000

    learner.process.send_signal(signal.SIGKILL)
    learner.process.wait(timeout=5)
    checkpoint, metadata = load_arrays(tmp_path / 'policy')  # the last atomic write is whole
    restarted = launch('learner', learner_parameters)
    match = restarted.wait_for(r'resumed from \S+ at (\d+) steps', timeout=60)
    assert int(match.group(1)) == metadata['env_steps'] >= 240_000
    restarted.wait_for(TRAINED, timeout=120)

    arrays, _ = load_arrays(tmp_path / 'policy')
    learned, optimal = exact_values('FrozenLake-v1', arrays['q_values'])
    assert learned >= 0.95 * optimal


STEPS_WITH_REPLAY = 170_000
"""Steps after the replay node's restart: with the steps before the kill, about the 200,000 of bench/fuzz_step_size."""


def learner_steps(learner) -> int:
    """The env steps of the learner's newest progress line (0 before the first)."""
    found = re.findall(r' steps=(\d+) ', learner.output())
    return int(found[-1]) if found else 0


@pytest.mark.slow
def test_kill_9_of_replay_buffer_and_recorder_keeps_the_rest_running_and_the_bag_readable(launch, tmp_path):
    env = launch('env_sim', ENV)
    recorder = launch('recorder', {'output': str(tmp_path / 'bag')})
    recorder.wait_for('subscribed to /rl/step', timeout=30)
    replay_parameters = {'persist_path': str(tmp_path / 'replay.npz'), 'persist_every': 500}
    replay = launch('replay_buffer', replay_parameters)
    learner = launch('learner', {
        'policy_path': str(tmp_path / 'policy'), 'epsilon_decay_steps': 50_000,
        'gamma': GAMMA, 'replay': True, 'replay_updates': 1, 'log_every': 100,
        'alpha': 0.02, 'replay_batch_size': 128,  # with replay, alpha 0.05 misses 95% on some seeds: see
        # test_fuzz_nodes and bench/fuzz_step_size.py (this setting: min 0.980 of optimal over seeds 0-39)
        'replay_wait': 0.1,  # paced, as that bench assumes: each step's mini-batch learned before the next
    })
    learner.wait_for(r'steps=[3-9]\d{4} ', timeout=120)
    replay.wait_for(r'persisted 1000 transitions', timeout=60)

    replay.process.send_signal(signal.SIGKILL)
    recorder.process.send_signal(signal.SIGKILL)
    replay.process.wait(timeout=5)
    recorder.process.wait(timeout=5)
    steps_at_kill = read_steps(tmp_path / 'bag', validate=False)  # readable up to the cut, never rewritten
    assert len(steps_at_kill) > 1000
    assert env.process.poll() is None and learner.process.poll() is None

    launch('replay_buffer', replay_parameters).wait_for(r'loaded \d+ transitions', timeout=30)
    # Counted from the replay node's return, not from the start: how many steps the learner makes alone
    # (from real steps only) while a new replay node starts is its speed, and this setting learns with replay.
    restarted_at = learner_steps(learner)
    wait_until(lambda: learner_steps(learner) >= restarted_at + STEPS_WITH_REPLAY, 180,
               f'{STEPS_WITH_REPLAY} steps of the learner after the replay node came back')
    learner.process.send_signal(signal.SIGINT)  # it saves its policy, then exits 0
    assert learner.process.wait(timeout=30) == 0, learner.output()[-2000:]
    arrays, _ = load_arrays(tmp_path / 'policy')
    learned, optimal = exact_values('FrozenLake-v1', arrays['q_values'])
    assert learned >= 0.95 * optimal
