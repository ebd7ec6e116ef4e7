"""``python -m meshparam``: the same as the ``meshparam`` command."""
from .cli import main

raise SystemExit(main())
