"""``python -m colloc``: the same as the ``colloc`` command."""

import sys

from colloc.apps.cli import main

sys.exit(main())
