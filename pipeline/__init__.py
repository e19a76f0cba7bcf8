"""jointflow's runtime: messages, keys, zenoh sessions, the operator adapter,
dataflows and the command line. Only this package knows zenoh."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("jointflow")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"
