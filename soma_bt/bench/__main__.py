"""`python -m soma_bt.bench [options]` = `soma-bt bench [options]`."""

import sys

from soma_bt.bench.cli import main

if __name__ == "__main__":
    sys.exit(main())
