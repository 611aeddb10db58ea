"""The `amps` command: study launcher, results and the entry points of every service."""

__version__ = "0.1.0"
