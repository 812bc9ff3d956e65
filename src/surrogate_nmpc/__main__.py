"""`python -m surrogate_nmpc`: the `surrogate-nmpc` command."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
