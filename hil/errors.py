"""User-facing errors: the CLI prints them as one line and exits with status 2 (input) or 1 (runtime)."""


class HilError(Exception):
    """An error a user can act on; its message is the whole story (no traceback is shown)."""

    exit_status = 1


class ConfigError(HilError):
    """A config file does not validate: the message names the file and the key."""

    exit_status = 2
