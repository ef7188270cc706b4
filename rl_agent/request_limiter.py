"""A token bucket per replay client, so no client can make the replay node do unbounded work.

A learner asks for K mini-batches per step message and keeps at most 4K
unanswered (``ReplayClient``), so an honest client is bounded by its own
round trips. A client that publishes requests as fast as DDS carries them is
not: the node would sample and publish for it without end, starving the
other learners and its own step topic. So each client (the random id of its
requests) has a bucket of ``burst`` tokens refilled at ``rate`` per second;
answering a request takes a token, and a request that finds none is refused
and counted.

A client whose bucket has refilled is forgotten: its state is then exactly a
new client's, so nothing is lost and the table holds only the clients that
asked within the last ``burst / rate`` seconds. At most ``max_clients`` are
held; a new client beyond them is refused until one is forgotten. Because a
slot is only freed when its bucket is full, each slot behaves as one bucket
whoever holds it, and requests under a fresh id each cannot escape the cap:
over any T seconds the node answers at most ``max_clients * (burst + rate * T)``.
The clock is passed in, so this is tested without sleeping. No ROS import.
"""

from __future__ import annotations

__all__ = ['RequestLimiter', 'OVER_RATE', 'TOO_MANY_CLIENTS']

OVER_RATE = 'request over the rate'
TOO_MANY_CLIENTS = 'request of one client too many'


class RequestLimiter:
    """Which requests to answer: at most ``burst`` at once and ``rate`` per second from each client.

    :param rate: tokens per second given back to each client.
    :param burst: tokens a client starts with and can save up.
    :param max_clients: clients tracked at once.
    """

    def __init__(self, rate: float, burst: int, max_clients: int = 64) -> None:
        self.rate = float(rate)
        self.burst = float(burst)
        self.max_clients = max_clients
        self.buckets: dict[int, tuple[float, float]] = {}  # client -> (tokens, when they were counted)

    def refusal(self, client: int, now: float) -> str | None:
        """Take a token of ``client`` at time ``now`` (seconds); the kind of refusal, None when answered."""
        if client not in self.buckets and len(self.buckets) >= self.max_clients:
            self._forget_refilled(now)
            if len(self.buckets) >= self.max_clients:
                return TOO_MANY_CLIENTS
        tokens = self._tokens(client, now)
        if tokens < 1.0:
            self.buckets[client] = (tokens, now)
            return OVER_RATE
        self.buckets[client] = (tokens - 1.0, now)
        return None

    def _tokens(self, client: int, now: float) -> float:
        tokens, then = self.buckets.get(client, (self.burst, now))
        return min(self.burst, tokens + max(0.0, now - then) * self.rate)

    def _forget_refilled(self, now: float) -> None:
        for client in [client for client in self.buckets if self._tokens(client, now) >= self.burst]:
            del self.buckets[client]
