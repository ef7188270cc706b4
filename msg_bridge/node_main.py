"""The one ``main()`` shape every ros2_rl node uses.

It initialises rclpy, builds the node (a ConfigError there prints one line
naming the parameter and exits with status 2, no traceback), spins it on the
EventsExecutor (the fastest executor in the Jazzy wheels, see
bench/closed_loop.py), and on SIGINT, SIGTERM or an external shutdown lets
the node finish (``node.close()``: save tables, close bags) before it exits.
A signal only sets a flag, read between callbacks, so no callback is cut in half.

The loop calls ``spin_once`` with a short timeout rather than ``spin()``: in
the Jazzy wheels the EventsExecutor's ``spin()`` busy-waits at 100% CPU and
never returns on SIGINT, while ``spin_once`` sleeps and lets shutdown through.
A node ends its own run by setting ``node.finished`` (and may set
``node.exit_status`` for the process, as the recorder does when a disk fails); a callback that meets an
error the user must fix (a policy file that does not fit the env) stores it in
``node.failure`` rather than raising through the executor, which would log a
stack trace: the loop then ends with the same one line and exit status 2.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from msg_bridge.errors import ConfigError, PolicyFileError

__all__ = ['run_node']

SPIN_TIMEOUT = 0.1


class _StopRequest:
    """Set by SIGINT or SIGTERM, read by the spin loop between callbacks.

    A handler that raised KeyboardInterrupt instead could land inside a
    callback run by the executor's C++ code, which turns it into a
    RuntimeError and an exit status of 1.
    """

    requested = False

    @classmethod
    def handle(cls, signum: int, frame) -> None:
        cls.requested = True


def run_node(build: Callable[[], Node], args: list[str] | None = None) -> int:
    """Run a node until a signal, an external shutdown or ``node.finished``; returns the exit status."""
    # Python's own handlers, not rclpy's: the context stays valid until close() has
    # logged, saved and published its last words.
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as error:  # e.g. "-p env:=": rcl cannot parse the ROS arguments
        print(f'error: {str(error).split(", at ")[0]}', file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, _StopRequest.handle)
    signal.signal(signal.SIGTERM, _StopRequest.handle)
    node = None
    try:
        node = build()
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok() and not getattr(node, 'finished', False) and not _StopRequest.requested:
            executor.spin_once(timeout_sec=SPIN_TIMEOUT)
            if getattr(node, 'failure', None) is not None:
                raise node.failure
    except (ConfigError, PolicyFileError) as error:
        print(f'error: {error}', file=sys.stderr)
        return 2
    except ExternalShutdownException:
        pass
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return getattr(node, 'exit_status', 0)
