"""``python -m zswarm ...`` is the ``zswarm`` command."""

import sys

from zswarm.cli import main

if __name__ == "__main__":
    sys.exit(main())
