"""The one version of kkl-casadi (``setup.cfg`` reads it with ``attr:``)."""

__version__ = "0.2.0"
