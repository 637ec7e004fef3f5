"""``python -m derive``: regenerate generated/ (see derive/generate.py)."""

import sys

from derive.generate import main

sys.exit(main())
