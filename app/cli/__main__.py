"""``python -m app.cli``: the ``oscl`` command line without the installed script."""

import sys

from app.cli.parser import main

sys.exit(main())
