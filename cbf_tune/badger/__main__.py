"""``python -m cbf_tune.badger``: see :mod:`cbf_tune.badger.plugin`."""

import sys

from .plugin import main

sys.exit(main())
