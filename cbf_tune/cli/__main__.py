"""``python -m cbf_tune.cli``: the same as the ``cbf-tune`` command."""

import sys

from .main import main

sys.exit(main())
