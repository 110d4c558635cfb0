"""``python -m ugvlearn`` is the same as the ``ugvlearn`` command."""

from ugvlearn.cli import main

raise SystemExit(main())
