"""HODFC ground control station: mocap over Zenoh in, MAVLink velocity setpoints out."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hodfc-gcs")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+source"
