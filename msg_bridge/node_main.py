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

Before any of that, ``--help`` (or ``-h``) outside the ``--ros-args`` block
prints the node's parameters from the config classes its ``main`` names and
exits 0: no rclpy context, no node, no DDS participant, so it is quick and a
recorder writes no bag. Once the node is built, every parameter given on the
command line or in a params file that the node did not declare gets one
warning naming the closest declared name, and a params file with no entry for
the node one warning (``params_files``); the node starts all the same, as ROS
nodes do.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from msg_bridge.errors import ConfigError, PolicyFileError
from msg_bridge.node_help import ParameterGroup, help_text, unknown_parameter_warnings, wants_help
from msg_bridge.params_files import unmatched_params_files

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


def _help_requested(arguments: list[str]) -> bool:
    try:
        user_arguments = remove_ros_args(arguments)
    except (_rclpy.RCLError, _rclpy.UnknownROSArgsError):
        return False  # rclpy.init reports the malformed ROS arguments in one line
    return wants_help(user_arguments[1:])


def _warn_unknown_parameters(node: Node, groups: Sequence[ParameterGroup], arguments: list[str]) -> None:
    # Jazzy's rclpy has no public accessor for the overrides; _parameter_overrides is the dict
    # declare_parameter reads, holding what rcl matched to this node ("/**", its name, its full name).
    given = node._parameter_overrides.keys()
    declared = node.list_parameters([], 0).names
    for line in unknown_parameter_warnings(given, declared, groups):
        node.get_logger().warning(line)
    for line in unmatched_params_files(arguments, node.get_fully_qualified_name()):
        node.get_logger().warning(line)


def run_node(build: Callable[[], Node], args: list[str] | None = None,
             parameters: Sequence[type | ParameterGroup] = ()) -> int:
    """Run a node until a signal, an external shutdown or ``node.finished``; returns the exit status.

    :param build: makes the node (after rclpy.init); its module's docstring opens ``--help``.
    :param args: the command line, program name first (None: ``sys.argv``).
    :param parameters: the config classes the node declares, for ``--help``.
    """
    arguments = sys.argv if args is None else args
    groups = [group if isinstance(group, ParameterGroup) else ParameterGroup(group) for group in parameters]
    if _help_requested(arguments):
        docstring = sys.modules[build.__module__].__doc__ or ''
        sys.stdout.write(help_text(Path(arguments[0]).name, docstring, groups))
        return 0
    # Python's own handlers, not rclpy's: the context stays valid until close() has
    # logged, saved and published its last words.
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as error:  # e.g. "-p env:=": rcl cannot parse the ROS arguments
        print(f'error: {str(error).split(", at ")[0]}', file=sys.stderr)
        return 2
    except _rclpy.UnknownROSArgsError as error:  # e.g. "--ros-args --help": help goes before --ros-args
        print(f'error: unknown ROS arguments {error} (this program\'s own options, such as --help, go before '
              '--ros-args)', file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, _StopRequest.handle)
    signal.signal(signal.SIGTERM, _StopRequest.handle)
    node = None
    try:
        node = build()
        _warn_unknown_parameters(node, groups, arguments)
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
