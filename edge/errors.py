"""The project's error base: a problem with the user's input, reported as one line, never a traceback."""


class ConeracerError(ValueError):
    """Bad input (a file, a payload, a flag). The message names what is wrong and what to do."""


class HarnessError(RuntimeError):
    """The harness around the car failed (a lock-step peer that never answered, a process that died):
    not the car's doing and not a protocol event. The CLI prints one line and exits 3."""
