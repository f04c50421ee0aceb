"""The hub: the mailbox between the tasks and the driver, a small actor next to the driver."""

from __future__ import annotations

from typing import Any

import ray

from td3lab.sweep.ray.protocol import TAKE_BYTES, Event, Hello, Push


@ray.remote(num_cpus=0, max_restarts=0)
class Hub:
    """The mailbox between the tasks and the driver; it lives next to the driver.

    Tasks call it (Ray tasks cannot call their driver); the driver takes what arrived every
    half second. It holds messages only until then, and it fences attempts: once an attempt
    of a run says hello, anything an earlier attempt of that run still sends is dropped.
    """

    def __init__(self) -> None:
        self.events: list[Event] = []
        self.current: dict[str, str] = {}
        self.restores: dict[tuple[str, str], list[Any]] = {}

    def hello(self, name: str, attempt: str, hello: Hello) -> bool:
        self.current[name] = attempt
        self.events.append(Event("hello", name, attempt, hello))
        return True

    def fulfil(self, name: str, attempt: str, refs: list[Any]) -> None:
        self.restores[(name, attempt)] = refs  # [ObjectRef of the Folder] or [None]

    def restore(self, name: str, attempt: str) -> list[Any] | None:
        return self.restores.pop((name, attempt), None)

    def push(self, name: str, attempt: str, push: Push) -> bool:
        if self.current.get(name) != attempt:
            return False
        self.events.append(Event("push", name, attempt, push))
        return True

    def take(self, max_bytes: int = TAKE_BYTES) -> list[Event]:
        """What arrived, oldest first, up to about max_bytes of files (at least one)."""
        n, size = 0, 0
        while n < len(self.events) and (n == 0 or size < max_bytes):
            message = self.events[n].message
            size += message.nbytes() if isinstance(message, Push) else 0
            n += 1
        events, self.events = self.events[:n], self.events[n:]
        return events
