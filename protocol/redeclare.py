"""Zenoh subscribers and queryables that can be declared again (transport over lossy links, issue 17; no paper
section).

On a UDP link Zenoh 1.10 sends each declaration once and never repairs a lost one: a lost subscriber
declaration means the other side never sends that key here, a lost queryable declaration that no query reaches
it. A second declaration costs a few bytes, so the programs declare again while a symptom lasts
(decoder.link_watch) or a few times after the session starts (protocol.session.EncoderPublisher). Zenoh sends
nothing for a second subscriber or queryable on a key its session already declared (measured: 0 bytes), so
each new declaration is on a variant of the key that matches it all the same, with a `$*` (zero or more
characters) put into its first chunk: `mbvp/s/info` -> `$*mbvp/s/info`, `m$*bvp/s/info`, ..., `$*m$*bvp/s/info`, ...
A variant has no wildcard-free prefix, so Zenoh sends it in full rather than as a reference to a key expression
it declared on that link before: a lost one of those (measured: the batch right behind the handshake, lost or
overtaken, holds them) would make every later declaration that names it useless, the repair included. A put to
a wildcard subscription carries its key in full: a few bytes more per sample, only where it was repaired. The old
declarations stay (undeclaring one whose successor was lost would break a route that worked); only the newest
one's callback acts, so every sample or query is handled once however many of them the local session holds.
"""
from __future__ import annotations

import itertools
import threading


def variant(key: str, n: int) -> str | None:
    """The n-th spelling of `key` that matches the same samples: 0 the key itself, then its first chunk with a
    `$*` put before each of its characters or after the last, then with two of them, ... (2^(L+1) - 1 variants
    for a first chunk of L characters); None when there are no more. The wildcard goes into the first chunk so
    that a variant has no wildcard-free prefix: Zenoh then sends it in full, not as a reference to a key
    expression it declared earlier on that link (a lost one would make every later declaration naming it
    useless, the repair included)."""
    first, slash, rest = key.partition("/")
    if n == 0:
        return key
    for size in range(1, len(first) + 2):
        for places in itertools.combinations(range(len(first) + 1), size):
            n -= 1
            if n == 0:
                cut = [0, *places, len(first)]
                return "$*".join(first[a:b] for a, b in zip(cut, cut[1:])) + slash + rest
    return None


class Redeclarable:
    """One subscriber or queryable on `key`, `declare(key, callback)` making it (e.g.
    `zsession.declare_subscriber`); `again()` declares it once more, on the next variant of the key (nothing
    when they ran out). Each sample or query goes to `callback` once, from the newest declaration; the older
    ones hand theirs to `stale` (a queryable's: drop the query unanswered)."""

    def __init__(self, key: str, declare, callback, stale=None):
        self.key = key
        self._declare, self._callback, self._stale = declare, callback, stale
        self._lock = threading.Lock()
        self._all: list = []
        self._newest = -1
        self._closed = False
        self.again()

    @property
    def count(self) -> int:
        """How many declarations of it there are."""
        return len(self._all)

    def again(self) -> None:
        with self._lock:
            if self._closed:
                return
            n = len(self._all)
            key = variant(self.key, n)
            if key is None:
                return
            if n == 0:
                self._newest = 0       # the first one acts at once

            def act(x, n=n):
                if n == self._newest:
                    self._callback(x)
                elif self._stale is not None:
                    self._stale(x)
            self._all.append(self._declare(key, act))
            self._newest = n           # from now on this one acts (until now the previous one did)

    def undeclare(self) -> None:
        """Undeclare every declaration of it; `again` does nothing from now on."""
        with self._lock:
            self._closed = True
            for d in self._all:
                d.undeclare()
            self._all.clear()
