"""``python -m pipeline`` is the ``radtri`` command."""

import sys

from pipeline.cli import main

sys.exit(main())
