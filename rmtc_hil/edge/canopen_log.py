"""canopen's log records as one line each on stderr, never a traceback.

canopen logs errors from its Notifier callbacks with ``logger.exception`` (a malformed SDO, a
callback that raised): through Python's last-resort handler those became multi-line tracebacks on
the daemon's and the emulator's stderr. The CLI routes the ``canopen`` logger through its own
handler (:func:`rmtc_hil.logs.configure`: WARNING and above, everything with ``-v``), as
``rmtc-hil <command>: canopen: <level>: <message> (<exception>)``.

:func:`route_canopen_logging` is the same for library use (no CLI): when the ``canopen`` logger has
none of our handlers yet, it gets one at WARNING (``rmtc-hil: canopen: <level>: …``). The drive
factory and the emulator call it when they open the bus; under the CLI it leaves the CLI's in place.
"""

from __future__ import annotations

import logging

from rmtc_hil.logs import HANDLER_PREFIX, make_handler

_HANDLER_NAME = HANDLER_PREFIX + "-canopen"


def route_canopen_logging() -> None:
    """Idempotent: one handler on the ``canopen`` logger (ours, or the CLI's), no propagation to the root's."""
    log = logging.getLogger("canopen")
    if any((h.get_name() or "").startswith(HANDLER_PREFIX) for h in log.handlers):
        return
    log.addHandler(make_handler(_HANDLER_NAME, level=logging.WARNING))
    log.propagate = False
