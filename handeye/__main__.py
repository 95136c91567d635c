"""``python -m handeye``: the same as the ``handeye`` command."""

import sys

from handeye.cli import main

sys.exit(main())
