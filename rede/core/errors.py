"""The one base class for errors caused by the user's input (files, values, options).

The ``rede`` command prints these as a single line and exits with status 2; anything else is
a bug and keeps its traceback. Each stage subclasses it (``ObjectSetError``, ``ConfigError``...).
"""


class UserError(ValueError):
    """Bad input: the message names the file or value at fault."""
