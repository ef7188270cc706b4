"""The rclpy side of ``RosVectorEnv``: a context, a node and an executor of its own, and replies asked again.

Why a module of its own: the Gymnasium env (``rl_agent.gym_env``) is about episodes, spaces and the
lockstep protocol; this is about reaching the env node: topics, services, spinning until a condition
holds or a timeout names what never came. Steps arrive and actions leave as bytes
(``msg_bridge.wire``): one message of one layout each way per vector step.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

from msg_bridge.topics import ACTION_TOPIC, ENV_INFO_HEARD, ENV_INFO_TOPIC, STEP_TOPIC, latched_qos, stream_qos

__all__ = ['Link', 'call_asking_again', 'ASK_AGAIN_AFTER']

ASK_AGAIN_AFTER = 2.0
"""Seconds after which an unanswered reset is asked again (a server may drop a reply to a client not yet matched)."""

def call_asking_again(client, request, spin_once: Callable[[], None], timeout: float, what: str):
    """The first reply to a request a second copy does not change, asked again every ``ASK_AGAIN_AFTER`` s.

    A server that has not yet matched this client's reply reader drops its reply (Fast DDS waits for that
    match only briefly; on a loaded machine discovery takes longer), so one request could wait forever.
    """
    deadline, futures = time.monotonic() + timeout, []
    while not any(future.done() for future in futures):
        if time.monotonic() > deadline:
            raise TimeoutError(f'timed out after {timeout:g} s waiting for a reply from {what} '
                               f'(asked {len(futures)} times)')
        futures.append(client.call_async(request))
        asked = time.monotonic()
        while not any(future.done() for future in futures) and time.monotonic() - asked < ASK_AGAIN_AFTER:
            spin_once()
    return next(future for future in futures if future.done()).result()


class Link:
    """The rclpy side, in a context of its own, so a Gymnasium script needs no rclpy set-up of its own."""

    def __init__(self, namespace: str, env_node: str) -> None:
        import rclpy
        from rclpy.experimental import EventsExecutor

        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context)
        self.node = self.executor = None
        try:
            self.node = rclpy.create_node('gym_env', namespace=namespace, context=self.context,
                                          start_parameter_services=False)
            self.executor = EventsExecutor(context=self.context)  # as the nodes spin (DESIGN rule 11)
            self.executor.add_node(self.node)
            self._connect(env_node)
        except Exception:  # a bad namespace or node name: nothing stays on the graph
            self.close()
            raise

    def _connect(self, env_node: str) -> None:
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters
        from std_msgs.msg import Float64MultiArray, String
        from std_srvs.srv import Trigger

        self.infos: list[String] = []
        self.steps: deque[bytes] = deque(maxlen=64)  # serialized step messages, read by msg_bridge.wire
        self.info_subscription = self.node.create_subscription(
            String, ENV_INFO_TOPIC, lambda msg: self.infos.append(msg), latched_qos(ENV_INFO_HEARD))
        self.node.create_subscription(Float64MultiArray, STEP_TOPIC, lambda msg: self.steps.append(msg), stream_qos(),
                                      raw=True)
        self.actions = self.node.create_publisher(Float64MultiArray, ACTION_TOPIC, stream_qos())
        self.step_topic = self.node.resolve_topic_name(STEP_TOPIC)
        self.reset_name = f'{env_node}/reset'
        self.reset_client = self.node.create_client(Trigger, self.reset_name)
        self.trigger = Trigger.Request
        self.parameters_name = f'{env_node}/set_parameters'
        self.parameters_client = self.node.create_client(SetParameters, self.parameters_name)

        def seed_request(seed: int) -> SetParameters.Request:
            value = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=seed)
            return SetParameters.Request(parameters=[Parameter(name='reset_seed', value=value)])

        self.seed_request = seed_request

    def name(self, relative: str) -> str:
        return self.node.resolve_topic_name(relative)

    def call(self, client, request, timeout: float, what: str):
        self.spin_until(client.service_is_ready, timeout, f'the service {what}')
        return call_asking_again(client, request, lambda: self.executor.spin_once(timeout_sec=0.01), timeout, what)

    def spin_until(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                raise TimeoutError(f'timed out after {timeout:g} s waiting for {what}')
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        import rclpy

        if self.executor is not None:
            self.executor.shutdown()
        if self.node is not None:
            self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
