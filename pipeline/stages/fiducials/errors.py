"""The error of stage 1."""

from __future__ import annotations

class FiducialError(ValueError):
    """The interior orientation of a scan cannot be fixed; the message names the scan."""
