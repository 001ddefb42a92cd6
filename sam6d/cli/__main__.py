"""``python -m sam6d.cli``: the ``sam6d`` command."""

import sys

from . import main

sys.exit(main())
