"""``python -m niva.cli ...`` (what the Makefile and ``torchrun -m niva.cli train`` run): the ``niva`` command."""

import sys

from niva.cli import main

sys.exit(main())
