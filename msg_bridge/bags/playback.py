"""The player's core, without ROS: its settings and when each recorded message is due.

Playback keeps the recorded spacing of log times divided by ``rate``: a
message recorded ``dt`` after the first one is due ``dt / rate`` after
playback started, plus the time spent paused. ``play_next`` sends one message
at once while paused and moves the schedule so the rest keep their spacing.
Times are nanoseconds; the caller passes the wall clock in, so this is tested
without waiting.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

from msg_bridge.bags.reader import BagMessage
from msg_bridge.config import option, validate
from msg_bridge.errors import ConfigError

__all__ = ['PlayerConfig', 'Playback', 'parse_remap']


@dataclass
class PlayerConfig:
    bag: str = option('', 'bag directory (or .mcap file) to play')
    rate: float = option(1.0, 'playback speed, as a multiple of the recorded speed', low=0.001, high=1000.0)
    loop: bool = option(False, 'start again from the beginning at the end')
    topics: str = option('', 'comma-separated topics to play; empty: all')
    remap: str = option('', 'comma-separated renames old:=new, e.g. "/rl/step:=/replay/step"')
    start_offset: float = option(0.0, 'seconds into the bag to start from', low=0.0, high=1e9)
    duration: float = option(0.0, 'seconds of the bag to play (0: to the end)', low=0.0, high=1e9)
    start_paused: bool = option(False, 'wait for ~/resume (or ~/play_next) before sending anything')
    clock: float = option(0.0, 'publish the bag time on /clock at this many Hz (0: no /clock)',
                          low=0.0, high=10_000.0)
    wait_for_subscribers: int = option(0, 'wait until each topic has this many subscribers', low=0)
    exit_when_done: bool = option(True, 'exit once the bag has been played (never with loop)')
    qos_depth: int = option(1000, 'history depth of the playback publishers', low=1, high=1_000_000)

    def __post_init__(self) -> None:
        validate(self)
        if not self.bag:
            raise ConfigError('parameter bag is empty: name the bag to play')
        parse_remap(self.remap)

    def topic_list(self) -> list[str] | None:
        names = [name.strip() for name in self.topics.split(',') if name.strip()]
        return names or None


def parse_remap(text: str) -> dict[str, str]:
    """``"/a:=/b,/c:=/d"`` as {'/a': '/b', '/c': '/d'}.

    :raises ConfigError: for an entry without ``:=``.
    """
    remap = {}
    for entry in (e.strip() for e in text.split(',') if e.strip()):
        old, separator, new = entry.partition(':=')
        if not separator or not old or not new:
            raise ConfigError(f'parameter remap: {entry!r} is not old:=new')
        remap[old.strip()] = new.strip()
    return remap


class Playback:
    """Hands out recorded messages when they are due, with pause, resume and step."""

    def __init__(self, messages: Callable[[], Iterator[BagMessage]], rate: float, loop: bool,
                 now: int, paused: bool = False) -> None:
        self._source = messages
        self.rate = rate
        self.loop = loop
        self.paused_at: int | None = now if paused else None
        self.sent = 0
        self.loops = 0
        self._restart(now)

    def _restart(self, now: int) -> None:
        self._messages = self._source()
        self._next = next(self._messages, None)
        self._first = self._next.log_time if self._next is not None else 0
        self._origin = now

    @property
    def done(self) -> bool:
        return self._next is None

    @property
    def paused(self) -> bool:
        return self.paused_at is not None

    def due_time(self, message: BagMessage) -> int:
        return self._origin + int((message.log_time - self._first) / self.rate)

    def bag_time(self, now: int) -> int:
        """The recorded time that corresponds to ``now`` (what /clock publishes)."""
        moment = self.paused_at if self.paused_at is not None else now
        return self._first + int((moment - self._origin) * self.rate)

    def _take(self) -> BagMessage:
        message = self._next
        self._next = next(self._messages, None)
        self.sent += 1
        return message

    def _wrap(self, now: int) -> None:
        if self._next is None and self.loop and self.sent:
            self.loops += 1
            self._restart(now)

    def due(self, now: int) -> list[BagMessage]:
        """Every message due by ``now`` (none while paused)."""
        out = []
        while not self.paused and self._next is not None and self.due_time(self._next) <= now:
            out.append(self._take())
            self._wrap(now)
        return out

    def pause(self, now: int) -> None:
        if self.paused_at is None:
            self.paused_at = now

    def resume(self, now: int) -> None:
        if self.paused_at is not None:
            self._origin += now - self.paused_at
            self.paused_at = None

    def play_next(self, now: int) -> BagMessage | None:
        """While paused: the next message at once; the schedule moves so it was due now."""
        if self.paused_at is None or self._next is None:
            return None
        shift = self.paused_at - self.due_time(self._next)
        self._origin += shift
        message = self._take()
        self._wrap(now)
        return message
