"""The machinery every checker shares: the exception types, calling the student's function with its
errors turned into messages, comparing with the expected values, the hidden cases.

A checker is declared with :func:`checker`, which names the kit functions the exercise asks the
student to write (its *references*) and gives the checker a ``hidden`` argument:

* ``check_x(fn)`` runs the cases a student sees fail or pass in the notebook;
* ``check_x(fn, hidden=True)`` -- the call inside the check cell's ``BEGIN HIDDEN TESTS`` region,
  removed from student copies -- runs the same kinds of cases drawn from the grading seed
  (``$MMN_GRADING_SEED``, chosen by the instructor at grading time) while the references are
  disabled, so a student's function that merely calls the kit's own implementation fails.
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import functools
import importlib
import os
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..errors import MMNError
from ..utils import derive_seed

#: The environment variable holding the seed of the hidden cases (an integer).
GRADING_SEED_ENV = "MMN_GRADING_SEED"


class ExerciseFailed(MMNError, AssertionError):
    """A student's function disagrees with the kit (the message says on what, and how)."""


class NotAttempted(ExerciseFailed):
    """The student's function still raises ``NotImplementedError``."""


class ReferenceCalled(ExerciseFailed):
    """The student's function called the kit's implementation of the exercise (hidden cases)."""

    def __init__(self, message: str = "the function calls the kit's own implementation of this "
                                      "exercise; the exercise asks you to write it yourself"):
        super().__init__(message)


@dataclass(frozen=True)
class _Run:
    hidden: bool
    references: tuple[str, ...]
    exercise: str


_RUN: contextvars.ContextVar[_Run | None] = contextvars.ContextVar("mmn_exercise_run", default=None)


def grading_seed() -> int:
    """The seed of the hidden cases: ``$MMN_GRADING_SEED`` or 0."""
    value = os.environ.get(GRADING_SEED_ENV, "0")
    try:
        return int(value)
    except ValueError:
        raise ExerciseFailed(f"${GRADING_SEED_ENV} must be an integer, got {value!r}") from None


def case_rng(visible_seed: int) -> np.random.Generator:
    """The random stream of a checker's cases: ``visible_seed``'s in the notebook, one derived from
    the grading seed and the exercise in the hidden run."""
    run = _RUN.get()
    if run is not None and run.hidden:
        return np.random.default_rng(derive_seed(grading_seed(), "hidden", run.exercise, visible_seed))
    return np.random.default_rng(visible_seed)


def is_hidden() -> bool:
    run = _RUN.get()
    return bool(run and run.hidden)


def _resolve(dotted: str) -> Callable:
    """The function a dotted name (``mmn.geometry.se3_from_xyzrpy``, ``mmn.robotcar.CameraModel.project``) names."""
    parts = dotted.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        try:
            obj: Any = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = obj.__dict__[attr] if isinstance(obj, type) else getattr(obj, attr)
        return obj
    raise ImportError(dotted)


def _raise_reference_called(*args, **kwargs):
    # runs with the DISABLED function's globals: reach this module by import, not by name
    raise __import__("mmn.exercises.base", fromlist=["ReferenceCalled"]).ReferenceCalled()


@contextlib.contextmanager
def references_disabled(names: tuple[str, ...]):
    """While inside, calling any of the named functions raises :class:`ReferenceCalled`, however
    it was imported (the functions' code is swapped, then restored)."""
    swapped = []
    try:
        for dotted in names:
            f = _resolve(dotted)
            f = getattr(f, "__func__", f)
            if getattr(f, "__code__", None) is None or f.__code__.co_freevars:
                continue                        # builtins and closures cannot be swapped
            swapped.append((f, f.__code__))
            f.__code__ = _raise_reference_called.__code__
        yield
    finally:
        for f, code in swapped:
            f.__code__ = code


def checker(*references: str):
    """Declare a checker: ``references`` are the kit functions the exercise rebuilds (dotted
    names). The decorated ``check(fn)`` gains ``hidden=False`` (see the module docstring).

    Example:
        >>> @checker("mmn.geometry.se3_from_xyzrpy")             # doctest: +SKIP
        ... def check_se3_from_xyzrpy(fn): ...
    """
    def wrap(check: Callable[[Callable], None]):
        @functools.wraps(check)
        def run(fn: Callable, hidden: bool = False) -> None:
            token = _RUN.set(_Run(bool(hidden), tuple(references), check.__name__))
            try:
                check(fn)
            finally:
                _RUN.reset(token)
        run.references = tuple(references)
        return run
    return wrap


@contextlib.contextmanager
def student_code():
    """Around a call of the student's function: in the hidden run, the references are disabled."""
    run = _RUN.get()
    if run is not None and run.hidden:
        with references_disabled(run.references):
            yield
    else:
        yield


# ======================================================================== messages
def _fmt(x: Any, precision: int = 4) -> str:
    """A compact, readable rendering of an input or output for messages."""
    try:
        import torch

        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
    except ImportError:  # pragma: no cover - torch is a dependency of the kit
        pass
    if isinstance(x, dict):
        return "{" + ", ".join(f"{k!r}: {_fmt(v, precision)}" for k, v in x.items()) + "}"
    if isinstance(x, (list, tuple)) and not all(np.isscalar(v) for v in x):
        return "(" + ", ".join(_fmt(v, precision) for v in x) + ")"
    a = np.asarray(x)
    if a.dtype == object:
        return repr(x)
    s = np.array2string(a, precision=precision, suppress_small=True, max_line_width=96, threshold=24,
                        edgeitems=3, separator=", ")
    if a.ndim >= 1 and a.size > 6:
        s += f"   shape {a.shape}"
    return s.replace("\n", "\n            ")


def _as_array(name: str, case: str, value: Any, what: str) -> np.ndarray:
    try:
        import torch

        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ExerciseFailed(f"{name}: case {case!r}: {what} should be numbers, got "
                             f"{type(value).__name__} ({e})") from None


def _call(fn: Callable, name: str, case: str, args: tuple, kwargs: dict | None = None,
          inputs: str = ""):
    """Call the student's function on deep copies of the inputs; turn its errors into messages."""
    if not callable(fn):
        raise ExerciseFailed(f"{name} should be a function, got {type(fn).__name__}")
    try:
        with student_code():
            return fn(*copy.deepcopy(args), **copy.deepcopy(kwargs or {}))
    except NotImplementedError:
        raise NotAttempted(f"{name} is not written yet: it raises NotImplementedError. Replace "
                           "'raise NotImplementedError()' in its cell with your code, run that cell, "
                           "then this one.") from None
    except ReferenceCalled:
        raise ReferenceCalled(f"{name} calls the kit's own implementation ({', '.join(_RUN.get().references)}) "
                              f"on the hidden case {case!r}: the exercise asks you to write it yourself") from None
    except ExerciseFailed:
        raise
    except Exception as e:  # noqa: BLE001 - any error of the student's code is reported
        raise ExerciseFailed(f"{name} raised {type(e).__name__}: {e}\n  case:     {case}\n"
                             f"  input:    {inputs}") from e


def _fail(name: str, case: str, inputs: str, expected: Any, got: Any, reference: str,
          detail: str = "", hint: str | None = None) -> None:
    msg = (f"{name} is not right yet (case: {case})\n"
           f"  input:    {inputs}\n"
           f"  expected: {_fmt(expected)}   <- {reference}\n"
           f"  got:      {_fmt(got)}")
    if detail:
        msg += f"\n  {detail}"
    if hint:
        msg += f"\n  hint:     {hint}"
    raise ExerciseFailed(msg)


def _compare(name: str, case: str, inputs: str, got: Any, expected: np.ndarray, reference: str,
             what: str = "the result", atol: float = 1e-6, rtol: float = 1e-6,
             hint: str | Callable[[np.ndarray], str | None] | None = None, exact: bool = False) -> None:
    """Fail unless ``got`` has ``expected``'s shape and values (within tolerances, NaN == NaN)."""
    expected = np.asarray(expected)
    g = _as_array(name, case, got, what)
    if g.shape != expected.shape:
        _fail(name, case, inputs, expected, got, reference,
              f"{what} has shape {g.shape}, expected {expected.shape}", _hint(hint, g))
    e = expected.astype(np.float64)
    if exact:
        ok = g == e
    else:
        ok = np.isclose(g, e, atol=atol, rtol=rtol, equal_nan=True)
    if not np.all(ok):
        bad = np.argwhere(~np.atleast_1d(ok))
        first = tuple(int(i) for i in bad[0]) if g.ndim else ()
        detail = f"{what}: {len(bad)} of {max(e.size, 1)} values differ"
        if g.ndim:
            detail += f", first at index {list(first)}: expected {e[first]:.6g}, got {g[first]:.6g}"
        _fail(name, case, inputs, expected, got, reference, detail, _hint(hint, g))


def _hint(hint, got: np.ndarray) -> str | None:
    """The hint for a wrong result (a recogniser that itself trips on the result gives none)."""
    if not callable(hint):
        return hint
    try:
        return hint(got)
    except Exception:  # noqa: BLE001 - a hint is a courtesy; the failure message stands without it
        return None


def _passed(name: str, cases: int, reference: str, extra: str = "") -> None:
    which = "hidden cases" if is_hidden() else "cases"
    print(f"✓ passed: {name} agrees with {reference} on {cases} {which}{extra}")


def _name(fn: Callable, default: str) -> str:
    return getattr(fn, "__name__", default) if callable(fn) else default
