"""A bus-less stand-in for CanTransport in the drive tests: it records what is sent and who registered."""

from __future__ import annotations

from typing import Any

from rmtc_hil.edge.transport import FakeClock


class RecordingTransport:
    """``send`` records (id, bytes) or raises ``fail``; ``register`` keeps the handler per id; a FakeClock."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.handlers: dict[int, Any] = {}
        self.now_ns = FakeClock(1_000_000_000)
        self.fail: Exception | None = None

    def register(self, arbitration_id: int, handler: Any, *, remote: bool = False) -> None:
        self.handlers[arbitration_id] = handler

    def send(self, arbitration_id: int, data: bytes) -> bool:
        if self.fail is not None:
            raise self.fail
        self.sent.append((arbitration_id, bytes(data)))
        return True
