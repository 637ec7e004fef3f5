"""``python -m pmcalib.derive``: regenerate generated/ (see pmcalib/derive/generate.py)."""

import sys

from .generate import main

sys.exit(main())
