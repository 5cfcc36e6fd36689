"""edge: the core of the perception appliance (nothing in here opens a device)."""

__version__ = "0.1.0"
