"""A config's scripted moves on its in-process emulator, on a simulated clock (the tune and hidden-plant tests)."""

from __future__ import annotations

import dataclasses
from typing import Any


def run_scripted_moves(cfg: Any, channel: str) -> list[Any]:
    """Run ``cfg``'s scripted moves against its emulator on the virtual ``channel``; the moves' history.

    Fails the test on a fault."""
    from rmtc_hil.app.compose import build_system
    from rmtc_hil.edge.loop import SimClock

    assert cfg.emulator is not None
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, channel=channel),
                              emulator=dataclasses.replace(cfg.emulator, bus=dataclasses.replace(cfg.emulator.bus,
                                                                                                 channel=channel)))
    with build_system(cfg, clock=SimClock(), realtime=False, source="test") as system:
        d = system.daemon
        d.finish_script()
        d.stop_on_fault = True
        system.run(duration_s=20.0, handle_signals=False)
        assert d.summary()["fault"] is None
        return list(d.moves.history)
