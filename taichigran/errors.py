"""User-facing errors: one line, no traceback (the CLI prints them and exits with status 2)."""


class UserError(Exception):
    """A mistake in the user's input (scene file, run folder, command-line option).

    The message is a single line that names the file, the key and what is allowed.
    """


class SimulationError(Exception):
    """A run that went wrong numerically (blow-up, non-finite values); reported in one line."""
