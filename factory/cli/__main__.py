"""`python -m factory.cli`: the same entry point as the `factory` console script."""

import sys

from factory.cli import main

sys.exit(main())
