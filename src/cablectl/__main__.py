"""Allow ``python -m cablectl``."""

import sys

from cablectl.cli import main

sys.exit(main())
