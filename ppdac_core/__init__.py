"""ppdac's core library: configuration, environments' shared loop, algorithms, storage."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ppdac")
except PackageNotFoundError:
    __version__ = "0.0.0+unknown"
