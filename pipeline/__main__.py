"""``python -m pipeline`` is the ``radtri`` command."""

from pipeline.cli import entry

entry()
