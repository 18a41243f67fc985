"""Limits of ``invaders serve`` per client: token buckets (key events, requests), one per
client address (bounded), and which address a request came from when it passed through a
trusted reverse proxy (``--trusted-proxy``: X-Forwarded-For, X-Real-IP)."""

from __future__ import annotations

import ipaddress
import time
from typing import Any

from collector.errors import InvadersError

#: Addresses whose buckets are remembered; past it, those refilled to the full are forgotten.
MAX_ADDRESSES = 10000


class RateBucket:
    """A token bucket: ``burst`` at once, refilled at ``rate`` a second (key events, requests)."""

    def __init__(self, burst: float, rate: float, now: float):
        self.burst, self.rate = burst, rate
        self.allowance, self.checked = float(burst), now

    def take(self, now: float) -> bool:
        """One more, if the bucket holds one (then it is taken)."""
        self.allowance = min(self.burst, self.allowance + (now - self.checked) * self.rate)
        self.checked = now
        if self.allowance < 1:
            return False
        self.allowance -= 1
        return True

    def full(self, now: float) -> bool:
        return self.allowance + (now - self.checked) * self.rate >= self.burst


class AddressLimit:
    """A :class:`RateBucket` per client address (bounded: refilled ones are forgotten)."""

    def __init__(self, burst: float, rate: float):
        self.burst, self.rate = burst, rate
        self.buckets: dict[str, RateBucket] = {}

    def take(self, address: str) -> bool:
        now = time.monotonic()
        if len(self.buckets) >= MAX_ADDRESSES:
            self.buckets = {a: b for a, b in self.buckets.items() if not b.full(now)}
            if len(self.buckets) >= MAX_ADDRESSES // 2:  # too many to remember: afresh
                self.buckets = {}
        bucket = self.buckets.get(address)
        if bucket is None:
            bucket = self.buckets[address] = RateBucket(self.burst, self.rate, now)
        return bucket.take(now)


def parse_trusted_proxies(values: list[str]) -> tuple:
    """``--trusted-proxy`` values (addresses or networks, ``10.0.0.0/8``) as networks, or one
    sentence naming the one that is neither."""
    networks = []
    for value in values:
        try:
            networks.append(ipaddress.ip_network(value.strip(), strict=False))
        except ValueError:
            raise InvadersError(
                f"--trusted-proxy {value!r} is not an IP address or network (e.g. 127.0.0.1, "
                "10.0.0.0/8)"
            ) from None
    return tuple(networks)


def client_address(remote: str | None, headers: Any, trusted: tuple) -> str:
    """The address a request came from: the peer's, or, when the peer is a trusted proxy, the
    client it names (``X-Forwarded-For``, read from the right: the first hop that is not a
    trusted proxy; else ``X-Real-IP``). What a client wrote into those headers itself is left
    of what the proxies appended, so it is never reached."""

    def address(text: str):
        try:
            return ipaddress.ip_address(text.strip().split("%")[0])
        except ValueError:
            return None

    peer = address(remote or "")
    if peer is None or not any(peer in net for net in trusted):
        return remote or "?"
    hops = [h for v in headers.getall("X-Forwarded-For", []) for h in v.split(",") if h.strip()]
    if not hops and headers.get("X-Real-IP"):
        hops = [headers["X-Real-IP"]]
    client = peer
    for hop in reversed(hops):
        ip = address(hop)
        if ip is None:  # not an address: the hop before it is what we know
            break
        client = ip
        if not any(ip in net for net in trusted):
            break
    return str(client)
