"""``python -m visionpad``: the same CLI as the ``visionpad`` command."""

import sys

from visionpad.cli.main import main

sys.exit(main())
