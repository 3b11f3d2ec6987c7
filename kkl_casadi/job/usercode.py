"""Where in the user's own system module or function an error was raised: ``kkl-casadi run
my_plants:f`` reports it in one line with that location (:func:`user_code_error`,
:func:`with_user_location`)."""

from __future__ import annotations

import os
import sysconfig
import traceback

from ..errors import KKLError, UserCodeError

__all__ = ["one_line", "user_code_error", "with_user_location"]


def one_line(text) -> str:
    """``text`` on one line (its lines joined by spaces)."""
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def _module_name(frame) -> str:
    return frame.f_globals.get("__name__", "") or ""


def _is_ours(frame) -> bool:
    name = _module_name(frame)
    return name == "kkl_casadi" or name.startswith("kkl_casadi.")


_LIBRARY_DIRS = tuple({os.path.realpath(p) + os.sep for key, p in sysconfig.get_paths().items()
                       if key in ("stdlib", "platstdlib", "purelib", "platlib")})


def _is_user(frame, top: str) -> bool:
    """Whether ``frame`` runs the user's code: the system's package, or a file that belongs
    neither to kkl-casadi nor to the Python installation."""
    name = _module_name(frame)
    if top and (name == top or name.startswith(top + ".")):
        return True
    path = frame.f_code.co_filename
    return not (path.startswith("<") or _is_ours(frame)
                or os.path.realpath(path).startswith(_LIBRARY_DIRS))


def _short_path(path: str) -> str:
    rel = os.path.relpath(path) if os.path.isabs(path) else path
    return path if rel.startswith("..") else rel


def _user_frames(exc: BaseException):
    """``(spec, phase, frames)`` for an exception that went through ``get_system`` while it
    imported (``phase == "import"``) or called (``"call"``) a user system; frames are the
    ``(frame, lineno)`` inner to ``get_system``.  None if it did not go through it."""
    import importlib

    from ..systems import catalogue

    frames = list(traceback.walk_tb(exc.__traceback__))
    at = next((i for i, (f, _) in enumerate(frames)
               if f.f_code is catalogue.get_system.__code__), None)
    if at is None:
        return None
    spec = frames[at][0].f_locals.get("spec")
    if not isinstance(spec, str) or ":" not in spec:
        return None     # a catalogue system: kkl-casadi's own code
    inner = frames[at + 1:]
    phase = ("import" if inner and inner[0][0].f_code is importlib.import_module.__code__
             else "call")
    return spec, phase, inner


def _location(exc: BaseException, inner, top: str) -> str | None:
    if isinstance(exc, SyntaxError) and exc.filename:
        return f"{_short_path(exc.filename)}:{exc.lineno}"
    user = [(f, ln) for f, ln in inner if _is_user(f, top)]
    if not user:
        return None
    frame, lineno = user[-1]
    return f"{_short_path(frame.f_code.co_filename)}:{lineno}"


def user_code_error(exc: BaseException) -> UserCodeError | None:
    """Describe in one line an exception raised by the user's own system module or function.

    ``kkl-casadi run my_plants:f`` imports ``my_plants`` and calls ``f()``
    (:func:`kkl_casadi.systems.get_system`); an exception raised there by the user's code is
    not a kkl-casadi bug.  Returns a :class:`~kkl_casadi.errors.UserCodeError` naming the system,
    the exception and its location (``file:line`` of the innermost frame in the user's files),
    or None when ``exc`` did not come from user code — including when kkl-casadi code called by
    the user's function raised, which is a kkl-casadi bug.
    """
    found = _user_frames(exc)
    if found is None:
        return None
    spec, phase, inner = found
    top = spec.partition(":")[0].split(".")[0]
    user_at = [i for i, (f, _) in enumerate(inner) if _is_user(f, top)]
    below = inner[user_at[-1] + 1:] if user_at else inner
    if any(_is_ours(f) for f, _ in below):
        return None
    loc = _location(exc, inner, top)
    what = exc.msg if isinstance(exc, SyntaxError) else one_line(exc)
    raised = f"{type(exc).__name__}" + (f": {what}" if what else "")
    at = f" (at {loc})" if loc else ""
    mod = spec.partition(":")[0]
    if phase == "import":
        return UserCodeError(f"importing module {mod!r} of system {spec!r} raised {raised}{at}; "
                             "fix the module so that it imports")
    return UserCodeError(f"system function {spec!r} raised {raised}{at}; fix it so that it "
                         "returns a kkl_casadi.SymbolicSystem")


def with_user_location(exc: KKLError) -> str:
    """The message of a KKLError, with where in the user's system module or function it was
    raised (a SymbolicSystem built with wrong shapes, an import that fails) when it came from
    there."""
    for source in (exc, exc.__cause__):
        found = _user_frames(source) if source is not None else None
        if found is None:
            continue
        spec, _, inner = found
        loc = _location(source, inner, spec.partition(":")[0].split(".")[0])
        if loc:
            return f"{exc} (system {spec!r}, at {loc})"
    return str(exc)
