"""``python -m eha_hil.cli``: the same as the ``eha-hil`` console script."""

import sys

from eha_hil.cli import main

sys.exit(main())
