"""The one exception type that the command line turns into a one-sentence error."""


class InvadersError(Exception):
    """A problem with the user's input or the disk, told in one sentence.

    The CLI prints the message and exits non-zero; it never shows a traceback for these.
    """
