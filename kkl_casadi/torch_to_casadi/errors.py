"""Errors of the deployment path (torch → CasADi → C)."""

from ..errors import KKLError


class DeployError(KKLError):
    """A model cannot be translated to CasADi, or an export cannot be written."""


class CompilerNotFoundError(DeployError):
    """The C sources were asked for a build but no C compiler was found."""
