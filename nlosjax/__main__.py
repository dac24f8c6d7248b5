"""``python -m nlosjax ...``: the ``nlosjax`` command line (:mod:`nlosjax.cli`)."""

from __future__ import annotations

import sys

from nlosjax.cli import main

if __name__ == "__main__":
    sys.exit(main())
