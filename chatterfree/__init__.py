"""chatterfree: distributed, chatter-free formation control of unicycle robots, co-simulated over Zenoh."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("chatterfree")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"
