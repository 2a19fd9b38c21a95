"""``python -m hil.transports.localbus CHANNEL [-v]``: the local bus hub in the foreground (as `hil bus`)."""

from ...runtime.lifeline import hold
from .hub import main

hold()  # started by `hil run`: die with it
raise SystemExit(main())
