"""``python -m slam.cli``: the ``lineslam`` command."""

import sys

from slam.cli import main

sys.exit(main())
