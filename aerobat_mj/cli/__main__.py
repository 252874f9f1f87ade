"""``python -m aerobat_mj.cli``: the same as the ``aerobat`` console script."""

import sys

from . import main

sys.exit(main())
