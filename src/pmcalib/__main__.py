"""``python -m pmcalib``: the command-line interface (see pmcalib.cli)."""

import sys

from pmcalib.cli import main

sys.exit(main())
