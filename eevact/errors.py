"""The one exception type that means "the user's input is wrong".

Stage code raises :class:`InputError` with a one-line message naming what is wrong (a
path, a field, a layer); the CLI prints it without a traceback and exits with code 2.
"""


class InputError(ValueError):
    """Bad input from the user: a missing or malformed file, an unmappable layer, a bad flag."""
