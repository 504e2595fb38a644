"""``python -m dexfuture.cli`` = the ``dexfuture`` console script."""

import sys

from dexfuture.cli import main

sys.exit(main())
