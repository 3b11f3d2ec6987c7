"""Option tables and their checks, below every stage.

:mod:`.stage1` (the presets of stage 1, :func:`resolve_stage1_options`), :mod:`.stage2` (the
presets of stage 2, :func:`resolve_stage2_options`), :mod:`.variants` (the one table of the
learned observers, :func:`canonical_variant`), :mod:`.regress` (the presets of ``kkl_regress``
in a run, :func:`resolve_regress_options`). :class:`kkl_casadi.SymbolicSystem` checks a
plant's ``stage1_options`` / ``stage2_options`` here, as the trainings do, without importing
them. Nothing here imports torch.
"""

from .dtypes import DTYPES, torch_dtype
from .stage1 import PRESETS as STAGE1_PRESETS
from .stage1 import resolve_stage1_options
from .stage2 import PRESETS as STAGE2_PRESETS
from .stage2 import default_nz, resolve_stage2_options
from .regress import resolve_regress_options
from .variants import LEARNED, LEGACY_VARIANTS, REGRESS, VARIANTS, canonical_variant, legacy_name

__all__ = ["DTYPES", "LEARNED", "LEGACY_VARIANTS", "REGRESS", "STAGE1_PRESETS",
           "STAGE2_PRESETS", "VARIANTS", "canonical_variant", "default_nz", "legacy_name",
           "resolve_regress_options", "resolve_stage1_options", "resolve_stage2_options",
           "torch_dtype"]
