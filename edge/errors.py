"""The project's error base: a problem with the user's input, reported as one line, never a traceback."""


class ConeracerError(ValueError):
    """Bad input (a file, a payload, a flag). The message names what is wrong and what to do."""
