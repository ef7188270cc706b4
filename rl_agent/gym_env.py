"""Gymnasium envs over ROS 2: a Gymnasium agent drives any node that speaks the step and action topics.

An RL user's agent (Stable-Baselines3, CleanRL, their own) expects a ``gymnasium.Env``; a ROS env
is a node in another process, or on another host. These classes are the client side of the
closed loop, so the env node stays the source of truth (DESIGN rule 3): a recorder on the same
topics logs the agent's run unchanged, and one env node with N envs is one ``VectorEnv`` step
per message.

``RosVectorEnv`` takes its spaces from ``rl/env_info``, resets through the env node's
``~/reset`` service and steps by publishing one action message and waiting for the step message
that answers it. Episodes end as Gymnasium's vector API declares for next-step autoreset, which
is what env_sim does: the step after a terminated or truncated one returns the first observation
of a new episode with reward 0, and the action given for it is ignored. ``RosEnv`` is the single
env over a node that hosts one env. Every wait has a timeout and ends in a ``TimeoutError`` that
names the topic or service, so a dead env node is an error, never a hang; a step the env node
sends again (it heard no action) is answered again, as the learner node does.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from msg_bridge.codec import ActionBatch, EnvInfo, StepBatch, action_rows, decode_env_info
from msg_bridge.errors import InvalidMessage
from msg_bridge.topics import ENV_INFO_TOPIC
from msg_bridge.wire import accept_step_bytes, action_wire, step_wire
from rl_agent.ros_link import ASK_AGAIN_AFTER, Link

__all__ = ['RosVectorEnv', 'RosEnv', 'spaces_of']

MAX_SEED = 2**63 - 1
TAKE_REPEATS_AFTER = 0.01
"""Seconds after the last step heard past which ``step()`` first takes what came meanwhile (a repeat of the
current step, not to be answered). env_sim sends a step again only after its ``resend_period`` (0.01 s at
least) without progress, or to a subscriber that joined (then the step is answered twice: a duplicate, which
env_sim counts and ignores), so a client back sooner has nothing to take; the take, a ``spin_once(0)``, costs
about 0.1 ms in the Jazzy wheels, a sixth of a 64-env CartPole round trip."""


def spaces_of(info: EnvInfo) -> tuple[gym.Space, gym.Space]:
    """One env's (observation space, action space) from its description.

    A state index (``num_states``) is ``Discrete``; other observations are an unbounded ``Box`` of
    ``observation_size`` float64 values. Actions are ``Discrete(num_actions)`` for one discrete action,
    else a float64 ``Box`` within the announced ``action_low`` and ``action_high`` (unbounded without them).
    """
    if info.num_states is not None and info.observation_size == 1:
        observation: gym.Space = gym.spaces.Discrete(info.num_states)
    else:
        observation = gym.spaces.Box(-np.inf, np.inf, (info.observation_size,), np.float64)
    if info.num_actions is not None and info.action_size == 1:
        return observation, gym.spaces.Discrete(info.num_actions)
    low = np.asarray(info.action_low if info.action_low is not None else [-np.inf] * info.action_size)
    high = np.asarray(info.action_high if info.action_high is not None else [np.inf] * info.action_size)
    return observation, gym.spaces.Box(low, high, (info.action_size,), np.float64)


class RosVectorEnv(VectorEnv):
    """The N envs of one env node as a Gymnasium vector env (next-step autoreset).

    :param namespace: where the env node's topics are (``/robot1``); '' for the root.
    :param env_node: the env node's name, whose ``~/reset`` service resets it.
    :param timeout: seconds to wait for the env description, a step or a reset before a ``TimeoutError``.
    :param first_env_index: which env node's envs, where several env nodes share the topics (each announces
        its first env index); without it, an env description from more than one env node is a ValueError.
    """

    metadata = {'autoreset_mode': AutoresetMode.NEXT_STEP}

    def __init__(self, namespace: str = '', env_node: str = 'env_sim', timeout: float = 10.0,
                 first_env_index: int | None = None) -> None:
        self.timeout = timeout
        self.link = Link(namespace, env_node)
        try:
            self.info = self._described(first_env_index)
        except Exception:
            self.link.close()
            raise
        self.num_envs = self.info.num_envs
        self.single_observation_space, self.single_action_space = spaces_of(self.info)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.current: StepBatch | None = None
        self.sent: bytes | None = None
        """The action message answering the current step, serialized (``msg_bridge.wire``), until it is answered."""
        self.step_wire, self.action_wire = step_wire(self.info), action_wire(self.info)
        self.env_order = self.info.first_env_index + np.arange(self.num_envs)
        self.heard_at = -np.inf
        """``time.monotonic()`` when the current step was heard."""
        self.dropped = 0
        self.reset_requests = 0
        """``~/reset`` requests sent so far, a second one for a reset unanswered after ``ASK_AGAIN_AFTER``."""

    def _described(self, first_env_index: int | None) -> EnvInfo:
        """The env description of the env node driven: the only one on the topic, or the one asked for."""
        link, topic = self.link, self.link.name(ENV_INFO_TOPIC)
        self.first_env_index, self.infos_checked = first_env_index, 0
        wanted = (lambda: bool(self._descriptions())) if first_env_index is None else (
            lambda: first_env_index in self._descriptions())
        which = '' if first_env_index is None else f' of envs from first_env_index={first_env_index}'
        link.spin_until(wanted, self.timeout, f'the env description{which} on {topic} (is the env node running?)')
        if first_env_index is not None:
            return self._descriptions()[first_env_index]
        try:  # each matched env node's latched description comes within a heartbeat of the match
            link.spin_until(lambda: len(link.infos) >= link.info_subscription.get_publisher_count(),
                            ASK_AGAIN_AFTER, 'the other env descriptions')
        except TimeoutError:
            pass  # a publisher that has described nothing yet is no env node to choose from
        self._refuse_to_guess()
        return next(iter(self._descriptions().values()))

    def _descriptions(self) -> dict[int, EnvInfo]:
        """The env descriptions heard so far, by first env index; what does not decode describes no env node."""
        infos = {}
        for msg in self.link.infos:
            try:
                info = decode_env_info(msg)
            except InvalidMessage:
                continue
            infos[info.first_env_index] = info
        return infos

    def _refuse_to_guess(self) -> None:
        """Without ``first_env_index``, a second env node heard (now or while waiting for a step) is a ValueError."""
        if self.first_env_index is not None or len(self.link.infos) == self.infos_checked:
            return
        self.infos_checked, infos = len(self.link.infos), self._descriptions()
        if len(infos) > 1:
            heard = ', '.join(f'{info.env} envs [{index}, {info.env_limit})' for index, info in sorted(infos.items()))
            raise ValueError(f'{len(infos)} env nodes describe their envs on {self.link.name(ENV_INFO_TOPIC)} '
                             f'({heard}): pass first_env_index to choose one')

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """New episodes in every env through the env node's ``~/reset``; non-empty ``options`` are refused.

        With ``seed``, the env node's ``reset_seed`` parameter is set first, so that reset draws from
        ``seed`` as a Gymnasium env's ``reset(seed=...)`` does (the same seed, the same episodes).
        """
        if options:
            raise ValueError(f'reset(options={options!r}): an env node resets through a Trigger service, which '
                             'takes no options')
        super().reset(seed=seed)
        link = self.link
        service = link.name(link.reset_name)
        self.sent = None  # it answered a step of the episodes this reset ends
        if seed is not None:
            if seed > MAX_SEED:
                raise ValueError(f'reset(seed={seed!r}): env_sim takes seeds up to 2**63 - 1 (an int64 parameter)')
            name = link.name(link.parameters_name)
            result = link.call(link.parameters_client, link.seed_request(int(seed)), self.timeout, name).results[0]
            if not result.successful:
                raise ValueError(f'reset(seed={seed!r}): {name} refused reset_seed: {result.reason}')
        link.spin_until(link.reset_client.service_is_ready, self.timeout, f'the service {service}')
        before = self.current if self.current is not None else self._wait(
            lambda batch: True, 'the env node to send its current step')

        def started(batch: StepBatch) -> bool:
            return bool((batch.step == 0).all() and (batch.episode > before.episode).all())

        futures, deadline = [self._ask_reset()], time.monotonic() + self.timeout
        while True:
            self._check_replies(futures, service)
            try:
                left = deadline - time.monotonic()
                self._wait(started, f'the first step after {service}', min(ASK_AGAIN_AFTER, left))
                break
            except TimeoutError:
                if time.monotonic() >= deadline:
                    raise TimeoutError(f'timed out after {self.timeout:g} s waiting for the first step after '
                                       f'{service} on {link.step_topic}') from None
                if not any(future.done() for future in futures):  # neither a reply nor new episodes: ask again
                    futures.append(self._ask_reset())
        if len(futures) > 1:
            self._take_the_last_reset(futures, service)
        return self._observations(self.current), {}

    def _ask_reset(self):
        self.reset_requests += 1
        return self.link.reset_client.call_async(self.link.trigger())

    def _check_replies(self, futures: list, service: str) -> None:
        for future in futures:
            if future.done() and not future.result().success:
                raise RuntimeError(f'{service} refused the reset: {future.result().message}')

    def _take_the_last_reset(self, futures: list, service: str) -> None:
        """Asked twice, a slow env node may reset twice: wait (briefly) for the replies, keep the newest episodes."""
        deadline = time.monotonic() + ASK_AGAIN_AFTER
        while not all(future.done() for future in futures) and time.monotonic() < deadline:
            self.link.executor.spin_once(timeout_sec=0.01)
        self._check_replies(futures, service)
        newest = self.current
        for msg in list(self.link.steps):
            batch = self._decode(msg)
            if batch is not None and (batch.step == 0).all() and (batch.episode > newest.episode).all():
                newest = batch
        self.link.steps.clear()
        self.current = newest

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        if self.current is None:
            raise RuntimeError('step() before reset(): call reset() first')
        rows = self._action_rows(actions)
        current = self.current
        if time.monotonic() - self.heard_at > TAKE_REPEATS_AFTER:
            self.link.executor.spin_once(timeout_sec=0)
        self.link.steps.clear()  # before the action, whatever came repeats the current step: not to be answered
        self.sent = self.action_wire.encode(action_rows(ActionBatch(current.env_index, current.episode, current.step,
                                                                    rows)))
        self.link.actions.publish(self.sent)
        # Worked out while the env node steps: every env one step on or, where its episode ended, at step 0 of
        # the next one (an ended episode that goes on instead is taken too).
        ended = current.terminated | current.truncated
        episode, step = current.episode + ended, np.where(ended, 0, current.step + 1)

        def follows(batch: StepBatch) -> bool:
            if np.array_equal(batch.step, step) and np.array_equal(batch.episode, episode):
                return True
            on = (batch.episode == current.episode) & (batch.step == current.step + 1)
            return bool((on | ended & (batch.episode == current.episode + 1) & (batch.step == 0)).all())

        batch = self._wait(follows, 'the step answering the action')
        self.sent = None
        return (self._observations(batch), batch.reward.copy(), batch.terminated.copy(), batch.truncated.copy(),
                {})

    def close_extras(self, **kwargs) -> None:
        self.link.close()

    def _action_rows(self, actions: np.ndarray) -> np.ndarray:
        """The action message's rows, (N, action_size); an action outside the action space is a ValueError."""
        values = np.asarray(actions, dtype=np.float64)
        if values.shape != self.action_space.shape:
            raise ValueError(f'actions of shape {values.shape}: the action space is {self.action_space}')
        space = self.single_action_space
        if isinstance(space, gym.spaces.Discrete):  # NaN fails every comparison, infinity one of them
            good = (values >= space.start) & (values < space.start + space.n) & (values == np.floor(values))
        else:
            good = (values >= space.low) & (values <= space.high) & np.isfinite(values)
        if not good.all():
            bad = ~good
            env = int(np.flatnonzero(bad.reshape(self.num_envs, -1).any(axis=1))[0])
            raise ValueError(f'action {np.asarray(actions)[env].tolist()!r} of env {env} is not in {space}')
        return values.reshape(self.num_envs, -1)

    def _observations(self, batch: StepBatch) -> np.ndarray:
        if isinstance(self.single_observation_space, gym.spaces.Discrete):
            return batch.observation[:, 0].astype(np.int64)
        return batch.observation.copy()

    def _wait(self, wanted: Callable[[StepBatch], bool], what: str, timeout: float | None = None) -> StepBatch:
        """The next whole step batch of this env node for which ``wanted`` holds; repeats are answered again."""
        found: list[StepBatch] = []

        def arrived() -> bool:
            self._refuse_to_guess()
            while self.link.steps and not found:
                batch = self._decode(self.link.steps.popleft())
                if batch is None:
                    continue
                if wanted(batch):
                    found.append(batch)
                elif self.sent is not None and self._is_current(batch):
                    self.link.actions.publish(self.sent)  # the env node sent its step again: it lacks our action
            return bool(found)

        limit = self.timeout if timeout is None else max(timeout, 0.0)
        self.link.spin_until(arrived, limit, f'{what} on {self.link.step_topic} (is the env node running?)')
        self.current, self.heard_at = found[0], time.monotonic()
        return self.current

    def _decode(self, serialized: bytes) -> StepBatch | None:
        """A step batch of all N envs in env order, or None for a message that is not one (counted)."""
        try:
            batch, faults = accept_step_bytes(serialized, self.step_wire, self.info)
            faults.raise_first()
        except InvalidMessage:
            self.dropped += 1
            return None
        expected = self.env_order
        if np.array_equal(batch.env_index, expected):  # env_sim sends its envs in order: nothing to sort
            return batch
        order = np.argsort(batch.env_index)
        if not np.array_equal(batch.env_index[order], expected):
            self.dropped += 1
            return None
        return StepBatch(**{name: getattr(batch, name)[order] for name in batch.__dataclass_fields__})

    def _is_current(self, batch: StepBatch) -> bool:
        current = self.current
        return current is not None and bool(((batch.episode == current.episode) & (batch.step == current.step)).all())


class RosEnv(gym.Env):
    """The one env of an env node that hosts one (``num_envs`` 1) as a ``gymnasium.Env``.

    Same parameters as ``RosVectorEnv``. After a terminated or truncated step, call ``reset()``.
    """

    metadata = {'render_modes': []}

    def __init__(self, namespace: str = '', env_node: str = 'env_sim', timeout: float = 10.0,
                 first_env_index: int | None = None) -> None:
        self.vector = RosVectorEnv(namespace, env_node, timeout, first_env_index)
        if self.vector.num_envs != 1:
            count = self.vector.num_envs
            self.vector.close()
            raise ValueError(f'RosEnv drives an env node of one env; {env_node!r} hosts num_envs={count} '
                             '(use RosVectorEnv, or start it with -p num_envs:=1)')
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[object, dict]:
        super().reset(seed=seed)
        observations, info = self.vector.reset(seed=seed, options=options)
        return observations[0], info

    def step(self, action) -> tuple[object, float, bool, bool, dict]:
        observations, rewards, terminated, truncated, info = self.vector.step(np.asarray([action]))
        return observations[0], float(rewards[0]), bool(terminated[0]), bool(truncated[0]), info

    def close(self) -> None:
        self.vector.close()
