"""``python -m rti_mpc`` runs the CLI."""

import sys

from .cli import main

sys.exit(main())
