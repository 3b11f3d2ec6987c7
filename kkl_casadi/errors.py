"""Typed exceptions of kkl-casadi.

Every error a user can cause (bad input, bad options, a broken system definition, unusable
checkpoints) derives from :class:`KKLError`, which derives from ``ValueError`` so that generic
``except ValueError`` handlers keep working.  Errors about the *type* of an argument are
:class:`InputTypeError`, which also derives from ``TypeError``.  Each message is one line that
names what is wrong and what to change; the ``kkl-casadi`` command prints it and exits with
status 2. :data:`USER_ERRORS` adds the errors of the stand-alone :mod:`linear_check`, which
the command treats the same way.
"""

from linear_check.errors import LinearCheckError


class KKLError(ValueError):
    """Base class of all kkl-casadi input errors."""


class InputTypeError(KKLError, TypeError):
    """An argument has the wrong type (e.g. a NumPy array where a torch tensor is expected)."""


class ExportError(KKLError):
    """A ``casadi.Function`` cannot be translated to torch (free symbols, unsupported op...)."""


class SystemDefinitionError(KKLError):
    """A symbolic system is ill-formed (wrong shapes, free symbols, bad domain...)."""


class UserCodeError(SystemDefinitionError):
    """The user's own system module or function raised while it was imported or called."""


class DataError(KKLError):
    """Numeric data is unusable: NaN/inf, wrong shape, outside the domain..."""


class CheckpointError(KKLError):
    """A checkpoint is missing, corrupt, of another kind, or from another system / Q / R."""


class ConfigError(KKLError):
    """An option, preset or weight matrix is invalid (e.g. R not positive definite)."""


#: Every exception class that means "the user's input is wrong" (one line, exit status 2).
USER_ERRORS = (KKLError, LinearCheckError)
