"""``python -m textdreamer``: the same entry point as the ``textdreamer`` script."""

import sys

from .cli import main

sys.exit(main())
