"""Typed exceptions of kkl-casadi.

Every error the toolkit raises on bad input derives from :class:`KKLError` and from
``ValueError`` (so generic ``except ValueError`` handlers keep working).
"""


class KKLError(ValueError):
    """Base class of all kkl-casadi input errors."""


class ExportError(KKLError):
    """A ``casadi.Function`` cannot be translated to torch (free symbols, unsupported op...)."""


class SystemDefinitionError(KKLError):
    """A symbolic system is ill-formed (wrong shapes, free symbols, bad domain...)."""


class DataError(KKLError):
    """Numeric data is unusable: NaN/inf, wrong shape, outside the domain..."""


class CheckpointError(KKLError):
    """A checkpoint is missing, corrupt, of another kind, or from another system / Q / R."""


class ConfigError(KKLError):
    """An option, preset or weight matrix is invalid (e.g. R not positive definite)."""
