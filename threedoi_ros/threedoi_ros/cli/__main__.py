"""`python -m threedoi_ros.cli`: the same as the `threedoi` command."""

import sys

from . import main

sys.exit(main())
