import sys

from .runtime.lifeline import hold

hold()  # a child of `hil run` dies with it (no-op otherwise)

from .cli import main  # noqa: E402

sys.exit(main())
