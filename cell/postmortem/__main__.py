"""``python -m cell.postmortem``: see :mod:`cell.postmortem.cli`."""

import sys

from cell.postmortem.cli import main

sys.exit(main())
