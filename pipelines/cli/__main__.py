"""`python -m pipelines.cli` runs the `tlocr` command."""

import sys

from pipelines.cli import main

sys.exit(main())
