"""rclpy logging for a running loop, without rclpy's frame inspection on every call.

rclpy's ``RcutilsLogger.log`` identifies its caller with ``inspect.getframeinfo`` on every
call, throttled or not, and ``inspect.getmodule`` walks ``sys.modules`` each time: about
0.4 ms of the interpreter a call on this machine (``bench/log_cost.py``), with the GIL held,
so longer than the idle part of a 1 kHz period. :class:`FastLogger` hands the same record to
the same C function rclpy ends in (``rclpy_logging_rcutils_log``: the console, ``/rosout``
and the log file as before, with the caller's function, file and line), after its own
level check and an optional throttle per call site, and reads the caller from
``sys._getframe`` (what :mod:`logging` does). Only for plain and throttled messages; the
other rclpy filters (``once``, ``skip_first``) are not offered.
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import Any

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.logging import LoggingSeverity


class FastLogger:
    """Log through a node's rcutils logger; ``throttle`` [s] per call site.

    Parameters
    ----------
    logger
        The node's logger (``node.get_logger()``): its name and level are used.

    """

    def __init__(self, logger: Any) -> None:
        self._logger = logger
        self._name = logger.name
        self._last: dict[tuple[Any, int], float] = {}
        self._paths: dict[str, str] = {}

    def log(self, severity: LoggingSeverity, message: str, throttle: float = 0.0,
            depth: int = 1) -> bool:
        """Log ``message``; False when below the logger's level or throttled.

        ``depth``: how many frames above this call the caller reported is.
        """
        if not self._logger.is_enabled_for(severity):
            return False
        frame = sys._getframe(depth)
        code = frame.f_code
        line = frame.f_lineno
        if throttle > 0.0:
            key = (code, line)
            now = time.monotonic()
            if now - self._last.get(key, -math.inf) < throttle:
                return False
            self._last[key] = now
        path = self._paths.get(code.co_filename)
        if path is None:
            path = self._paths[code.co_filename] = os.path.abspath(code.co_filename)
        _rclpy.rclpy_logging_rcutils_log(severity, self._name, message, code.co_name, path,
                                         line)
        return True

    def debug(self, message: str, throttle: float = 0.0) -> bool:
        """Log at DEBUG."""
        return self.log(LoggingSeverity.DEBUG, message, throttle, 2)

    def info(self, message: str, throttle: float = 0.0) -> bool:
        """Log at INFO."""
        return self.log(LoggingSeverity.INFO, message, throttle, 2)

    def warning(self, message: str, throttle: float = 0.0) -> bool:
        """Log at WARN."""
        return self.log(LoggingSeverity.WARN, message, throttle, 2)

    def error(self, message: str, throttle: float = 0.0) -> bool:
        """Log at ERROR."""
        return self.log(LoggingSeverity.ERROR, message, throttle, 2)
