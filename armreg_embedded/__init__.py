"""armreg: identify, tune, teach and play back a 3-joint arm over CAN."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("armreg")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
