"""``python -m lumenpose``: the ``lumenpose`` command."""

from lumenpose.transport.cli import main

raise SystemExit(main())
