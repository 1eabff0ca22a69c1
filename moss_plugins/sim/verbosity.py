"""How much robosuite prints: quiet by default (errors only), everything with ``set_verbose(True)``.

robosuite logs through the ``robosuite_logs`` logger: macro-file and optional-package warnings at
import, the controller configuration it loads for every env.  A filter on that logger, installed
before robosuite is first imported (``moss_plugins.sim`` does it on import), holds back everything
below ERROR unless verbose; ``moss collect`` and ``moss eval`` take ``--verbose``.
"""

from __future__ import annotations

import logging

ROBOSUITE_LOGGER = "robosuite_logs"


class _Gate(logging.Filter):
    verbose = False

    def filter(self, record: logging.LogRecord) -> bool:
        return self.verbose or record.levelno >= logging.ERROR


_GATE = _Gate()


def install() -> None:
    """Put the gate on robosuite's logger (idempotent)."""
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    if _GATE not in logger.filters:
        logger.addFilter(_GATE)


def set_verbose(verbose: bool) -> None:
    """Show (True) or hold back (False) robosuite's INFO and WARNING messages from now on."""
    install()
    _GATE.verbose = bool(verbose)
