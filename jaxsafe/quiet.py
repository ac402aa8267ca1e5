"""Silences two known, harmless messages of jaxsafe's dependencies (host code).

- ``mujoco.mjx`` tries to import NVIDIA Warp when it is first imported and, without it,
  prints ``Failed to import warp: No module named 'warp'`` and ``Failed to import
  mujoco_warp: No module named 'warp'`` to stdout. jaxsafe only needs Warp for the
  optional ``warp`` render backend, which says so itself when asked for.
- orbax logs ``Given directory is read only=<dir>`` (absl WARNING) whenever a checkpoint
  is opened for reading only, which is what evaluating or reading a run does.

Only these exact messages are dropped; anything else those imports print, and every
other log record, passes unchanged.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys

WARP_MESSAGES = (
    "Failed to import warp: No module named 'warp'",
    "Failed to import mujoco_warp: No module named 'warp'",
)
ORBAX_READ_ONLY_MESSAGE = "Given directory is read only=%s"


def import_mjx():
    """``mujoco.mjx``, imported with the two 'warp is missing' lines dropped.

    Returns:
        The ``mujoco.mjx`` module.
    """
    if "mujoco.mjx.warp" not in sys.modules:
        captured = io.StringIO()
        try:
            with contextlib.redirect_stdout(captured):
                import mujoco.mjx  # noqa: F401  (the import prints the lines)
        finally:
            for line in captured.getvalue().splitlines(keepends=True):
                if line.rstrip("\n") not in WARP_MESSAGES:
                    sys.stdout.write(line)
    import mujoco.mjx

    return mujoco.mjx


def warp_available() -> bool:
    """Whether MJX found ``warp-lang`` (``mujoco.mjx`` tries to import it on its import).

    Both the MuJoCo Warp physics (``jaxsafe.envs.physics``) and the Warp renderer
    (``jaxsafe.render.warp_backend``) need it.
    """
    try:
        import_mjx()
        import mujoco.mjx.warp as mjxw
    except ImportError:
        return False
    return bool(mjxw.WARP_INSTALLED)


class _DropOrbaxReadOnly(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.msg != ORBAX_READ_ONLY_MESSAGE


_FILTER = _DropOrbaxReadOnly()


def silence_orbax_read_only() -> None:
    """Drops orbax's 'Given directory is read only' warning (idempotent)."""
    logger = logging.getLogger("absl")
    if _FILTER not in logger.filters:
        logger.addFilter(_FILTER)
