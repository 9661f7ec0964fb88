"""``python -m nbv``: the ``nbv`` command (:mod:`nbv.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
