"""The one exception type a user can act on."""


class DbmcError(Exception):
    """A problem with the user's input: the message says what, where, and the fix.

    The CLI prints the message and exits with status 2, without a traceback.
    """
