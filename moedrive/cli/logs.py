"""Console output of the ``moedrive`` command: each log line once, library noise kept out of the user's face.

Why lines came out twice: ``import lightning`` gives the ``lightning`` logger a console handler of its own *and*
lets its records propagate to the root logger, which Hydra gives a console handler (and the run's
``moedrive.log`` file handler). :func:`route_library_logs` removes the libraries' own console handlers, so every
record goes through Hydra's handlers exactly once: once on the console, once in ``moedrive.log``.
"""

from __future__ import annotations

import logging
import sys
import warnings

# loggers that libraries give console handlers of their own on import
LIBRARY_LOGGERS = (
    "lightning",
    "lightning.pytorch",
    "lightning.fabric",
    "pytorch_lightning",
    "lightning_fabric",
)

# messages that advertise rather than inform (a record is dropped when its message starts with one of them)
ADVERTISEMENTS = ("💡 Tip:",)


class _DropAdvertisements(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith(ADVERTISEMENTS)


_DROP = _DropAdvertisements()


def quiet_library_warnings() -> None:
    """Hide third-party deprecation and future warnings (moedrive's own stay visible).

    They speak to the authors of the libraries, not to someone training a planner. Explicit ``-W`` options or
    ``PYTHONWARNINGS`` win: nothing is filtered then.
    """
    if sys.warnoptions:
        return
    for category in (DeprecationWarning, PendingDeprecationWarning, FutureWarning):
        warnings.filterwarnings("ignore", category=category)
        warnings.filterwarnings("default", category=category, module=r"moedrive(\.|$)")


def route_library_logs() -> None:
    """Send library log records through the root logger's handlers only (once each), minus advertisements.

    Call it after the libraries are imported (their import adds the handlers) and after Hydra configured
    logging. File handlers a user attached are kept; only console (stream) handlers are removed.
    """
    root_has_handlers = bool(logging.getLogger().handlers)
    for name in LIBRARY_LOGGERS:
        logger = logging.getLogger(name)
        if root_has_handlers:
            for handler in list(logger.handlers):
                if type(handler) is logging.StreamHandler:
                    logger.removeHandler(handler)
            logger.propagate = True
        if _DROP not in logger.filters:
            logger.addFilter(_DROP)
    # filters on a logger do not apply to records of its children: filter at the handlers too
    for handler in logging.getLogger().handlers:
        if _DROP not in handler.filters:
            handler.addFilter(_DROP)
