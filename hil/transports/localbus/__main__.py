"""``python -m hil.transports.localbus CHANNEL [-v]``: the local bus hub in the foreground (as `hil bus`)."""

from .hub import main

raise SystemExit(main())
