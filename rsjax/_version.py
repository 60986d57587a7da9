"""The package version, read from its installed metadata: pyproject.toml sets it, in one place."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("rsjax")
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"
