"""The learner's side of the closed loop, without ROS: env descriptions in, answers out.

A ``LearnerSession`` takes the env description (the first one builds the agent,
later ones of the same problem widen the accepted env ranges), then one
checked ``StepBatch`` at a time: it pairs rows into transitions, learns, and
returns the actions to send. A step the env sent again gets the answer it
already had, so no random draw depends on timing. It counts steps and
episodes, keeps the checkpoint schedule and stops at ``max_steps``: the node
does that (``account``) once the answer is sent, so the env steps meanwhile.

A checkpoint that fails on a full or broken disk is not fatal: the error is
reported once per kind, training goes on and the save is retried after
``retry_seconds`` (the clock is injected), so nothing is lost once space is
back. The learner node only wires topics to this object.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from msg_bridge.contract import ActionBatch, EnvInfo, EnvRanges, GroundTruthBatch, StepBatch
from msg_bridge.outputs import describe_write_error, is_disk_error
from msg_bridge.transitions import TransitionBuilder, Transitions
from rl_agent.algorithms import Agent, Explores, Propensities, algorithm_entry, build_agent, policy_metadata
from rl_agent.episode_stats import EpisodeStats
from rl_agent.policy_file import policy_exists, restore, save_arrays

__all__ = ['SessionPlan', 'LearnerSession']

RETRY_SECONDS = 5.0


@dataclass(frozen=True)
class SessionPlan:
    """What the session is asked to do, taken from the learner's parameters."""

    algorithm: str
    train: bool = True
    policy_path: str = ''
    max_steps: int = 0
    checkpoint_every: int = 0
    resume: bool = True
    log_every: int = 200
    retry_seconds: float = RETRY_SECONDS


@dataclass
class SaveState:
    """The checkpoint schedule: when the last save happened, and whether one is owed."""

    saved_at: int = 0
    """env steps at the last successful save"""
    owed: bool = False
    """a save was due but failed; retried from ``retry_at`` on"""
    retry_at: float = 0.0
    failures: int = 0
    last_error: str = ''
    saved_once: bool = False


@dataclass
class RegretSums:
    """Expected regret of the pulls so far, when the env publishes it (the bandits)."""

    total: float = 0.0
    pulls: int = 0


class LearnerSession:
    """:param config: the config of the plan's algorithm; the first env description builds the agent from it.
    :param log: where progress lines and notices go.
    :param warn: where a failed save (once per distinct error) and an env of another problem are reported.
    :param clock: monotonic seconds, injected so tests need no sleeping.
    """

    def __init__(self, plan: SessionPlan, config: object,
                 log: Callable[[str], object], warn: Callable[[str], object],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.plan = plan
        self.entry = algorithm_entry(plan.algorithm)
        self.config = config
        self.log = log
        self.warn = warn
        self.clock = clock
        self.info: EnvInfo | None = None
        self.envs = EnvRanges()
        self.agent: Agent | None = None
        self.builder: TransitionBuilder | None = None
        self.stats = EpisodeStats()
        self.saves = SaveState()
        self.regret = RegretSums()
        self.replayed = 0
        """Replayed mini-batches learned from, in the progress line once there is one."""
        self.answers: dict[int, tuple[bytes, ActionBatch]] = {}  # last answer per env node (its first env)
        self.done = False
        self.started = clock()
        self.first_step: float | None = None
        self.last_update: dict[str, float] = {}
        """the agent's metrics of its last update that reported any (``losses/td_loss``, ...)"""

    @property
    def training(self) -> bool:
        return self.plan.train and not self.done

    def add_env(self, info: EnvInfo) -> None:
        """Take an env node's description: the first builds the agent, later ones widen the env ranges."""
        if self.info is not None:
            if not info.same_problem(self.info):
                self.warn(f'ignored an env node serving another problem: {info}')
            elif self.envs.add(info):
                self.log(f'learning from envs {self.envs} now')
            return
        self.agent = build_agent(self.plan.algorithm, info, self.config)
        if not self.plan.train:
            restore(self.agent, self.plan.policy_path, self.plan.algorithm)
            self.log(f'loaded {self.plan.policy_path}')
        elif self.plan.resume and self.plan.policy_path and policy_exists(self.plan.policy_path):
            self._resume()
        self.info = info
        self.envs.add(info)
        self.builder = TransitionBuilder(info.action_size)
        self.stats.share_slots(self.builder.slots)
        self.log(f'{"train" if self.plan.train else "eval"}: {self.plan.algorithm} on {info.env} x{info.num_envs}')

    def _resume(self) -> None:
        """Go on from the last checkpoint: the arrays, the exploration schedule and the step count."""
        metadata = restore(self.agent, self.plan.policy_path, self.plan.algorithm)
        self.agent.steps = int(metadata.get('steps', 0))
        self.stats.steps = self.saves.saved_at = int(metadata.get('env_steps', 0))
        self.stats.episodes = int(metadata.get('episodes', 0))
        self.log(f'resumed from {self.plan.policy_path} at {self.stats.steps} steps')

    def answer(self, batch: StepBatch) -> ActionBatch | None:
        """Learn from a checked step batch, count it, and return the actions for it (None: nothing to send)."""
        reply, transitions = self.respond(batch)
        if transitions is not None:
            self.account(transitions)
        return reply

    def respond(self, batch: StepBatch) -> tuple[ActionBatch | None, Transitions | None]:
        """``answer`` less the counting: the actions, and the new transitions to ``account`` for (None: none, as
        for a step sent again)."""
        if self.done and self.plan.train or not len(batch):
            return None, None
        if self.first_step is None:
            self.first_step = self.clock()
        transitions, new = self.builder.add(batch.rows)
        key = int(batch.env_index[0])
        ids = batch.rows[:, :3].tobytes()
        known = self.answers.get(key)
        if not new.any() and known is not None and known[0] == ids:
            return known[1], None
        if self.training:
            self.last_update = self.agent.update(transitions) or self.last_update
        actions, propensity = self._act(batch)
        reply = ActionBatch(batch.env_index, batch.episode, batch.step,
                            np.asarray(actions, dtype=np.float64).reshape(len(batch), -1), propensity,
                            self.exploration())
        self.answers[key] = (ids, reply)
        return reply, transitions

    def _act(self, batch: StepBatch) -> tuple[np.ndarray, np.ndarray | None]:
        """The agent's actions for a batch, with their propensities when it offers them (None: unknown)."""
        if self.entry.offers(Propensities):
            return self.agent.act_with_propensity(batch.observation, explore=self.training,
                                                  env_index=batch.env_index)
        return self.agent.act(batch.observation, explore=self.training, env_index=batch.env_index), None

    def exploration(self) -> float:
        """The rate the agent explores with now: its epsilon when training, 0 when it serves its greedy policy,
        NaN for an agent without an epsilon (``Explores``); what each action row's ``exploration`` says."""
        if not self.entry.offers(Explores):
            return math.nan
        return float(self.agent.epsilon) if self.training else 0.0

    def learn_replayed(self, transitions: Transitions) -> None:
        """One ``gradient_step`` on a replayed mini-batch, which counts no env step."""
        if self.training:
            self.agent.gradient_step(transitions)
            self.replayed += 1

    def add_ground_truth(self, truth: GroundTruthBatch) -> None:
        self.regret.total += float(truth.regret.sum())
        self.regret.pulls += len(truth)

    def account(self, transitions: Transitions) -> None:
        """Count the moves, log every ``log_every`` episodes, checkpoint, and stop at ``max_steps``."""
        finished = self.stats.add(transitions, self.builder.slots_of(transitions))
        every_log = self.plan.log_every
        if finished and self.stats.episodes // every_log != (self.stats.episodes - finished) // every_log:
            self.log_progress()
        if not self.plan.train:
            return
        steps = self.stats.steps
        every = self.plan.checkpoint_every
        if every and steps - self.saves.saved_at >= every and not self.saves.owed:
            self.save()
        if self.plan.max_steps and steps >= self.plan.max_steps and not self.done:
            self.done = True
            self.save()  # before the line below: a watcher may read the policy as soon as it sees it
            self.log(f'training done after {steps} steps')

    @property
    def finished(self) -> bool:
        """Done training with the final policy on disk (or nowhere to put it)."""
        return self.done and (not self.plan.policy_path or not self.saves.owed)

    def tick(self) -> None:
        """Retry a save that a full or failing disk refused, once ``retry_seconds`` have passed."""
        if self.saves.owed and self.clock() >= self.saves.retry_at:
            self.save()

    def save(self) -> bool:
        """Write the policy file; on a disk error, report it and owe the save. Returns whether it is on disk."""
        if self.agent is None or not self.plan.policy_path or not self.plan.train:
            return True
        try:
            path = save_arrays(self.plan.policy_path, self.agent.state(), self._metadata())
        except OSError as error:
            if not is_disk_error(error):
                raise
            return self._save_failed(describe_write_error(error, self.plan.policy_path, 'policy_path'))
        recovered = self.saves.owed
        self.saves = SaveState(saved_at=self.stats.steps, failures=self.saves.failures, saved_once=True)
        self.log(f'saved policy to {path} at {self.stats.steps} steps' + (' (after a failed save)' * recovered))
        return True

    def _save_failed(self, text: str) -> bool:
        saves = self.saves
        if text != saves.last_error:
            self.warn(f'{text}; training goes on, the save is retried every {self.plan.retry_seconds:g} s')
        saves.owed, saves.last_error, saves.failures = True, text, saves.failures + 1
        saves.retry_at = self.clock() + self.plan.retry_seconds
        return False

    def _metadata(self) -> dict:
        return {
            **policy_metadata(self.plan.algorithm, self.agent), 'env': self.info.__dict__,
            'episodes': self.stats.episodes, 'env_steps': self.stats.steps, 'wall_seconds': self.clock() - self.started,
            'train_seconds': self.seconds_since_first_step(), 'recent_mean_return': self.stats.recent_mean(),
        }

    def seconds_since_first_step(self) -> float:
        return self.clock() - (self.first_step or self.started)

    def log_progress(self) -> None:
        elapsed = max(self.seconds_since_first_step(), 1e-9)
        line = (f'episodes={self.stats.episodes} steps={self.stats.steps} '
                f'mean_return={self.stats.recent_mean():.4g} sps={self.stats.steps / elapsed:.0f}')
        if self.builder is not None:
            gaps = self.builder.gaps
            line += f' missing_steps={gaps.missing}' + f' uncertain_gaps={gaps.uncertain}' * bool(gaps.uncertain)
        if self.plan.train and self.agent is not None:
            if self.entry.offers(Explores):
                line += f' epsilon={self.agent.epsilon:.3f}'
            line += f' updates={self.agent.steps}' + f' replayed={self.replayed}' * bool(self.replayed)
        self.log(line)
        if self.regret.pulls and self.info is not None:
            envs = self.info.num_envs
            self.log(f'ground truth: pulls={self.regret.pulls} cumulative_regret={self.regret.total:.6g} '
                     f'pulls_per_env={self.regret.pulls / envs:.6g} regret_per_env={self.regret.total / envs:.6g}')

    def pairing_summary(self) -> str:
        builder = self.builder
        if builder is None:
            return 'no steps'
        return f'{builder.repeated} repeated steps ignored, {builder.gaps.summary()}, {builder.rewound} rewound ids'
