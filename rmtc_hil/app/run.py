"""``rmtc-hil run CONFIG``: the control daemon on the configured bus, with its local control socket.

Starts disabled-safe: configures and enables the drives, holds position, and waits for moves from
``rmtc-hil ctl`` (and the config's ``script``). SIGINT/SIGTERM: a controlled stop (minimum-time stop
of the reference), then every drive disabled; a second signal stops at once. Any error: every drive
disabled, a one-line message, non-zero exit. A fault latches until ``rmtc-hil ctl clear``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging

from rmtc_hil.app.compose import build_system, bus_override
from rmtc_hil.config.system import load_system, refuse_virtual_without_emulator
from rmtc_hil.edge.ctl import CtlServer

log = logging.getLogger(__name__)


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil run CONFIG``: claim the control socket, start the drives and run the daemon until a
    stop signal or ``--duration``; exit status 0, or 1 if a fault latched."""
    cfg = load_system(args.config, bus=bus_override(args))
    refuse_virtual_without_emulator(cfg, "run")
    if args.socket is not None:
        cfg = dataclasses.replace(cfg, ctl=dataclasses.replace(cfg.ctl, socket_path=args.socket))
    # the control socket is claimed before any drive is touched: a second `run` on the same socket is
    # refused here, without configuring or enabling the drives the first one is running
    server = CtlServer(cfg.ctl.resolved_socket_path(), queue_size=cfg.ctl.queue_size, ready=False).start()
    try:
        system = build_system(cfg, rrd=args.rrd, viewer=args.viewer, connect=args.connect, source="run",
                              clear_faults=args.clear_faults, ctl=server)
    except BaseException:
        server.close()
        raise
    with system:
        server.status_extra = system.loop.stats.summary
        system._closers.append(server.close)
        server.ready = True
        log.info("%s on %s:%s, %d axes, control socket %s", cfg.drives.protocol.value,
                 cfg.drives.bus.interface.value, cfg.drives.bus.channel, len(cfg.drives.axes), server.path)
        log.info("%s", system.control_line())
        if system.rt_report is not None:
            log.info("%s", system.rt_report.line())
        result = system.run(duration_s=args.duration)
        summary = system.daemon.summary()
    log.info("stopped (%s) after %d cycles, %d overruns; %d moves; fault: %s; drives disabled", result.stop_reason,
             result.cycles, result.overruns, summary["moves_completed"], summary["fault"] or "none")
    return 0 if summary["fault"] is None else 1
