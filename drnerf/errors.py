"""The one exception type for user mistakes.

Raise :class:`UserError` (a ``ValueError``) for bad input: a wrong path, a corrupt file, a
nonsense number. The message names the input, the bad value and the fix. The CLI prints it as
one line and exits with status 2; library users can catch it as ``ValueError``.
"""


class UserError(ValueError):
    """Bad input from the user: printed as one line by the CLI, exit status 2."""
