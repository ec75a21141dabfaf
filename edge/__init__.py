"""The car: onboard runtime and the contracts shared with hil and training."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("coneracer")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"
