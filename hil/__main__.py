"""``python -m hil`` is the ``hil`` command."""

import sys

from hil.tools.cli import main

sys.exit(main())
