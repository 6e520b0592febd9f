"""``python -m ronaf.compensation.cli``: the ``ronaf`` command."""

import sys

from ronaf.compensation.cli.main import main

sys.exit(main())
