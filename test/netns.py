"""Test hosts made of Linux network namespaces, joined by veth links to one bridge.

Each host has only loopback and one veth with an address in 192.0.2.0/24
(TEST-NET-1, reserved for documentation: it exists nowhere but on these
links), and no route beyond it, so nothing a test host sends can leave the
test's own namespaces. Needs root and iproute2; ``TestNetwork.available()``
says why not where they cannot be made.
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import subprocess
from dataclasses import dataclass

__all__ = ['Host', 'TestNetwork']

SUBNET = '192.0.2'
_networks = itertools.count()


def _ip(*arguments: str) -> str:
    result = subprocess.run(['ip', *arguments], capture_output=True, text=True, timeout=10)
    if result.returncode != 0:
        raise RuntimeError(f'ip {" ".join(arguments)}: {result.stderr.strip()}')
    return result.stdout


@dataclass(frozen=True)
class Host:
    namespace: str
    address: str
    switch_port: str

    def command(self, argv: list[str]) -> list[str]:
        return ['ip', 'netns', 'exec', self.namespace, *argv]


class TestNetwork:
    """``with TestNetwork(4) as hosts:`` gives four hosts on one link; all are removed on exit."""

    __test__ = False  # not a pytest class

    def __init__(self, count: int) -> None:
        self.prefix = f'rl{os.getpid() % 10000}n{next(_networks)}'
        self.switch = f'{self.prefix}sw'
        self.hosts = [Host(f'{self.prefix}h{i}', f'{SUBNET}.{10 + i}', f'{self.prefix}p{i}') for i in range(count)]

    @staticmethod
    def available() -> str | None:
        """None where test hosts can be made, else the reason they cannot."""
        if shutil.which('ip') is None:
            return 'iproute2 (ip) is not installed'
        if os.geteuid() != 0:
            return 'network namespaces need root'
        probe = f'rlprobe{os.getpid()}'
        try:
            _ip('netns', 'add', probe)
        except RuntimeError as error:
            return f'cannot make a network namespace: {error}'
        _ip('netns', 'del', probe)
        return None

    def __enter__(self) -> list[Host]:
        try:
            _ip('netns', 'add', self.switch)
            _ip('-n', self.switch, 'link', 'add', 'br0', 'type', 'bridge')
            _ip('-n', self.switch, 'link', 'set', 'br0', 'up')
            for number, host in enumerate(self.hosts):
                self._add_host(number, host)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self.hosts

    def _add_host(self, number: int, host: Host) -> None:
        link = f'{self.prefix}v{number}'
        _ip('netns', 'add', host.namespace)
        _ip('link', 'add', link, 'type', 'veth', 'peer', 'name', host.switch_port)
        _ip('link', 'set', link, 'netns', host.namespace)
        _ip('link', 'set', host.switch_port, 'netns', self.switch)
        _ip('-n', self.switch, 'link', 'set', host.switch_port, 'master', 'br0')
        _ip('-n', self.switch, 'link', 'set', host.switch_port, 'up')
        _ip('-n', host.namespace, 'addr', 'add', f'{host.address}/24', 'dev', link)
        _ip('-n', host.namespace, 'link', 'set', link, 'up')
        _ip('-n', host.namespace, 'link', 'set', 'lo', 'up')

    def port_counters(self, host: Host) -> dict[str, int]:
        """Received bytes, packets and multicast packets at the switch port of a host."""
        text = _ip('-s', '-n', self.switch, 'link', 'show', host.switch_port)
        numbers = re.search(r'RX:.*\n\s+(\d+)\s+(\d+)\s+\d+\s+\d+\s+\d+\s+(\d+)', text)
        received, packets, multicast = (int(value) for value in numbers.groups())
        return {'bytes': received, 'packets': packets, 'multicast': multicast}

    def __exit__(self, *exc_info) -> None:
        for namespace in [host.namespace for host in self.hosts] + [self.switch]:
            pids = subprocess.run(['ip', 'netns', 'pids', namespace], capture_output=True, text=True).stdout.split()
            for pid in pids:
                subprocess.run(['kill', '-9', pid], capture_output=True)
            subprocess.run(['ip', 'netns', 'del', namespace], capture_output=True)
