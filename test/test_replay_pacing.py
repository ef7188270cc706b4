"""``replay_wait``: the learner holds each action until the mini-batches asked for with its step are learned.

A replay node slower than the learner is made, not hoped for: mini-batches of
32,768 rows (3 MB each) take the replay node far longer to sample and send
than the learner takes to answer a one-env step. Unpaced, the learner runs
ahead and learns from far fewer (measured: 0.44 a step against 1.13, resets
included); paced, from one mini-batch per step message, the replay_updates it
asked for. The counts come from
the learner's own closing lines, and the number of steps from its
``training done after N steps``.
"""

from __future__ import annotations

import re
import signal

import pytest

from rl_agent.processes import wait_until

STEPS = 200
BATCH = 32_768


def replayed_share(launch, replay_wait: float) -> tuple[int, int, int, int]:
    """(env steps, mini-batches requested, learned, actions sent late) of one run on a slow replay node."""
    env = launch('env_sim', {'env': 'FrozenLake-v1', 'num_envs': 1, 'resend_period': 2.0})
    replay = launch('replay_buffer', {'capacity': 1000})
    replay.wait_for('storing transitions', timeout=30)
    learner = launch('learner', {'max_steps': STEPS, 'exit_when_done': True, 'replay': True, 'replay_updates': 1,
                                 'replay_batch_size': BATCH, 'replay_wait': replay_wait})
    steps = int(learner.wait_for(r'training done after (\d+) steps', timeout=120).group(1))
    learner.process.wait(timeout=30)
    env.interrupt(timeout=5)
    output = learner.output()
    learned = re.search(r'replay: learned from (\d+) of (\d+) requested mini-batches of \d+(.*)', output)
    assert learned, output[-2000:]
    late = re.search(r'(\d+) actions sent after waiting', learned.group(3))
    return steps, int(learned.group(2)), int(learned.group(1)), int(late.group(1)) if late else 0


@pytest.mark.slow
def test_replay_wait_learns_one_mini_batch_per_step_where_unpaced_the_learner_runs_ahead(launch):
    steps, requested, learned, late = replayed_share(launch, replay_wait=1.0)
    print(f'paced: {learned} of {requested} mini-batches learned in {steps} steps, {late} actions sent late')
    assert late <= 2  # the store is empty at the first step: its request goes unanswered
    assert learned >= requested - late and requested >= steps >= STEPS  # one per step message, resets too

    # The control: without replay_wait the same setting does starve the learner of replay.
    unpaced_steps, _, unpaced, late = replayed_share(launch, replay_wait=0.0)
    print(f'unpaced: {unpaced} mini-batches learned in {unpaced_steps} steps')
    assert unpaced_steps >= STEPS and late == 0
    assert unpaced < unpaced_steps <= learned  # fewer than one a step, where paced had one a step message


@pytest.mark.slow
def test_replay_wait_a_replay_node_that_stops_answering_slows_the_learner_never_stalls_it(launch):
    launch('env_sim', {'env': 'FrozenLake-v1', 'num_envs': 1, 'resend_period': 2.0})
    replay = launch('replay_buffer', {'capacity': 1000})
    replay.wait_for('storing transitions', timeout=30)
    learner = launch('learner', {'max_steps': 400, 'exit_when_done': True, 'replay': True, 'replay_updates': 1,
                                 'replay_wait': 0.02, 'log_every': 1})
    learner.wait_for(r'episodes=\d+ steps=\d+', timeout=60)
    replay.process.send_signal(signal.SIGSTOP)  # alive on the graph, answering nothing
    try:
        stopped_at = int(re.findall(r'episodes=\d+ steps=(\d+)', learner.output())[-1])
        learner.wait_for(r'training done after \d+ steps', timeout=60)
    finally:
        replay.process.send_signal(signal.SIGCONT)
    learner.process.wait(timeout=30)
    late = re.search(r'(\d+) actions sent after waiting 0.02 s', learner.output())
    assert stopped_at < 400 and late, learner.output()[-2000:]
    # Each unanswered request holds one action 0.02 s; with max_pending (4 x replay_updates) unanswered, the
    # learner asks no more and acts at once, until the client forgets them (after 1 s) and asks again.
    assert int(late.group(1)) >= 4



def resends_while_held(launch) -> tuple[str, str]:
    """The learner's and env_sim's logs of a run in which every answer is held (replay_wait 0.3 s: the
    replay node is stopped, alive on the graph, answering nothing) while env_sim sends its step again every
    0.1 s (its watch period), for at least 8 step messages."""
    env = launch('env_sim', {'env': 'FrozenLake-v1', 'num_envs': 1, 'resend_period': 0.01})
    replay = launch('replay_buffer', {'capacity': 1000})
    replay.wait_for('storing transitions', timeout=30)
    learner = launch('learner', {'replay': True, 'replay_updates': 1, 'replay_wait': 0.3, 'log_every': 1})
    learner.wait_for(r'episodes=\d+ steps=\d+', timeout=60)
    replay.process.send_signal(signal.SIGSTOP)
    try:
        # A progress line closes an episode, whose steps may be from before the stop: the steps after the
        # first line printed since are all the stopped node's.
        before = learner_steps(learner)
        wait_until(lambda: learner_steps(learner) > before, 60, 'a progress line after the stop')
        after = learner_steps(learner)
        wait_until(lambda: learner_steps(learner) >= after + 8, 60, '8 steps with the replay node stopped')
    finally:
        replay.process.send_signal(signal.SIGCONT)
    learner.interrupt(timeout=10)
    env.interrupt(timeout=5)
    return learner.output(), env.output()


def learner_steps(learner) -> int:
    return int(re.findall(r'episodes=\d+ steps=(\d+)', learner.output())[-1])


@pytest.mark.slow
def test_replay_wait_a_step_sent_again_asks_for_no_mini_batch_and_its_held_answer_goes_once(launch):
    learner, env = resends_while_held(launch)
    ignored = env.split('stopping:')[-1]
    second_answers = sum(int(count) for count in re.findall(r'(\d+) (?:stale|duplicate)', ignored))
    late = int(re.search(r'(\d+) actions sent after waiting', learner).group(1))
    print(f'{late} actions sent late, {second_answers} answers env_sim ignored (stale or duplicate)')
    # Each step with the node stopped was held its 0.3 s. Before, none was (0 late): each repeat asked for
    # one more mini-batch and held one more copy of the answer, until max_pending (4) was reached and the
    # next repeat sent the answer at once, so the env moved on before its mini-batches were learned.
    assert late >= 8, learner[-2000:]
    assert second_answers <= 2, env[-2000:]  # the held answer went once (a repeat may cross its release)
