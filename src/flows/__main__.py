"""`python -m flows` is the same as the `flows` command."""

import sys

from flows.cli import main

sys.exit(main())
