"""
MeSO's own constructor arguments: one table of checks, read both by the constructors (bad input fails before any
environment is built) and by ``check_parameters`` (``sb3-meso compare`` runs it on a grid's hyperparameters
before any run starts); and the constructors' answer to a mistyped keyword.
"""

import difflib
import inspect
import math
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import Schedule

from sb3_meso.common.objective import FORWARD_KL_GRADIENTS

ALPHA_PRIME_SCHEDULES = ("linear", "constant")


def _is_real_number(value: Any) -> bool:
    """An int or float (NumPy's too), not a bool and not a string that looks like a number."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _check_non_negative(name: str, value: Any) -> float:
    if not _is_real_number(value) or not math.isfinite(value) or value < 0:
        raise ValueError(f"`{name}` must be a finite float >= 0, got {value!r}")
    return float(value)


def _check_ratio_clip(name: str, ratio_clip: Any) -> tuple[float, float]:
    message = f"`{name}` must be a pair (lo, hi) of floats with 0 < lo <= 1 <= hi, got {ratio_clip!r}"
    # A tuple, or the list that a model zip's JSON turns it into; a string or a dict is not a pair of numbers
    if not isinstance(ratio_clip, (tuple, list)) or len(ratio_clip) != 2 or not all(map(_is_real_number, ratio_clip)):
        raise ValueError(message)
    lo, hi = (float(bound) for bound in ratio_clip)
    if not (0.0 < lo <= 1.0 <= hi < math.inf):
        raise ValueError(message)
    return lo, hi


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"`{name}` must be an int >= 1, got {value!r}")
    return int(value)


def _check_horizon(name: str, value: Any) -> int | None:
    # YAML's ``1e6`` is a float: a whole number of steps is accepted as one
    if value is None:
        return None
    if not _is_real_number(value) or not math.isfinite(value) or value < 1 or value != int(value):
        raise ValueError(f"`{name}` must be None or a whole number of steps >= 1, got {value!r}")
    return int(value)


def _check_forward_kl_gradient(name: str, value: Any) -> str:
    if not isinstance(value, str) or value not in FORWARD_KL_GRADIENTS:
        raise ValueError(f"`{name}` must be one of {FORWARD_KL_GRADIENTS}, got {value!r}")
    return value


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"`{name}` must be a bool, got {value!r}")
    return value


def _check_optional_bool(name: str, value: Any) -> bool | None:
    if value is not None and not isinstance(value, bool):
        raise ValueError(f"`{name}` must be a bool or None, got {value!r}")
    return value


def schedule_multiplier(schedule: Schedule, progress_remaining: float) -> float:
    """A callable ``alpha_prime_schedule``'s value, which must be a finite number >= 0 (``alpha'`` is an entropy weight)."""
    try:
        value = schedule(progress_remaining)
    except Exception as error:
        raise ValueError(
            f"`alpha_prime_schedule` raised {type(error).__name__}: {error} at progress_remaining={progress_remaining}"
        ) from error
    # A 0-d tensor or array is a number too; a string or a bool is not
    if isinstance(value, (th.Tensor, np.ndarray)) and value.ndim == 0:
        value = value.item()
    if not _is_real_number(value) or not math.isfinite(value) or value < 0:
        raise ValueError(
            f"`alpha_prime_schedule` returned {value!r} at progress_remaining={progress_remaining}; "
            "it must return a finite number >= 0"
        )
    return float(value)


def _check_alpha_prime_schedule(name: str, schedule: Any) -> str | Schedule:
    if isinstance(schedule, str) and schedule in ALPHA_PRIME_SCHEDULES:
        return schedule
    if callable(schedule):
        # Probed now, so that a broken schedule fails before any environment step is spent, at the ends and the
        # middle of the range it receives (the progress is clamped to [0, 1], see ``clamped_progress``)
        for progress_remaining in (1.0, 0.5, 0.0):
            schedule_multiplier(schedule, progress_remaining)
        return schedule
    raise ValueError(
        f"`{name}` must be one of {ALPHA_PRIME_SCHEDULES} or a callable progress_remaining -> multiplier, got {schedule!r}"
    )


def horizon_progress(num_timesteps: int, horizon: int) -> float:
    """
    The progress remaining of a fixed horizon of ``horizon`` steps, ``1 - t/H`` (the paper's ``1 - t/T``), computed
    as SB3 computes its own (so that ``H`` equal to ``learn``'s budget gives SB3's progress, bit for bit), clamped to
    ``[0, 1]`` (see :func:`clamped_progress`).
    """
    return clamped_progress(1.0 - float(num_timesteps) / float(horizon))


def clamped_progress(progress_remaining: float) -> float:
    """
    SB3's progress remaining, clamped to ``[0, 1]``: it goes below 0 when ``learn`` overshoots its budget (several
    envs, or ``train_freq`` in episodes), where ``alpha'`` would otherwise turn negative.
    """
    return min(max(progress_remaining, 0.0), 1.0)


# Each of MeSO's arguments and its check: ``check(name, value)`` returns the value to store or raises ValueError.
PARAMETER_CHECKS: dict[str, Callable[[str, Any], Any]] = {
    "beta": _check_non_negative,
    "alpha_prime_weight": _check_non_negative,
    "alpha_prime_schedule": _check_alpha_prime_schedule,
    "alpha_prime_horizon": _check_horizon,
    "ratio_clip": _check_ratio_clip,
    "n_ratio_samples": _check_positive_int,
    "forward_kl_gradient": _check_forward_kl_gradient,
    "compile_update": _check_optional_bool,
    "bf16_matmul": _check_bool,
}


def checked(name: str, value: Any) -> Any:
    """
    One of MeSO's arguments as it is stored, checked by its entry in :data:`PARAMETER_CHECKS`.

    :param name: the argument's name
    :param value: its value
    :return: the value to store (``ratio_clip`` as a tuple of floats, ``alpha_prime_horizon`` as an int, ...)
    :raise ValueError: the value is not one the argument takes
    """
    return PARAMETER_CHECKS[name](name, value)


def warn_if_ratio_is_one(n_ratio_samples: int, beta: float) -> None:
    """
    Warn where valid values do not give the paper's objective: one sample cannot estimate ``log Z(s)``. With
    ``beta = 0`` the ratio does not enter the loss, so there is nothing to warn about.

    :param n_ratio_samples: the checked ``n_ratio_samples``
    :param beta: the checked ``beta``
    """
    if n_ratio_samples == 1 and beta > 0:
        warnings.warn(
            "MeSO: n_ratio_samples=1 cannot estimate log Z(s), so the importance ratio pi_Q/pi is always 1. Under "
            "forward_kl_gradient='score' (the default) the forward-KL term then has zero expected gradient and only "
            "adds noise; under 'pathwise' it scales the entropy bonus to alpha (1 - beta). Use n_ratio_samples >= 2 "
            "for the paper's objective.",
            UserWarning,
            # warn <- this function <- MeSOMixin._set_meso_parameters <- the constructor <- the caller
            stacklevel=4,
        )


def keyword_names(function: Callable[..., Any]) -> list[str] | None:
    """
    The names ``function`` can be called with as keywords, or ``None`` where it takes any (``**kwargs``).

    :param function: a function, a class (its constructor's parameters) or a class's ``__init__``
    :return: the names, in the signature's order (``self`` left out)
    """
    parameters = inspect.signature(function).parameters.values()
    if any(parameter.kind is inspect.Parameter.VAR_KEYWORD for parameter in parameters):
        return None
    keywords = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return [parameter.name for parameter in parameters if parameter.kind in keywords and parameter.name != "self"]


def unexpected_keyword_error(constructor: Callable[..., Any], keywords: Iterable[str]) -> TypeError | None:
    """
    Python's own ``TypeError`` for the first of ``keywords`` that ``constructor`` does not take, with the closest
    name it does take (``MeSO.__init__() got an unexpected keyword argument 'bta'; did you mean 'beta'?``).

    :param constructor: a class's ``__init__``
    :param keywords: the names of the keyword arguments it is called with, in the call's order
    :return: the error, or ``None`` where it takes them all (or any keyword, through ``**kwargs``)
    """
    names = keyword_names(constructor)
    if names is None:
        return None
    for keyword in keywords:
        if keyword not in names:
            close = difflib.get_close_matches(keyword, names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            return TypeError(f"{constructor.__qualname__}() got an unexpected keyword argument {keyword!r}{hint}")
    return None


def parameter_errors(parameters: dict[str, Any]) -> list[str]:
    """One message per bad value among MeSO's arguments in ``parameters`` (other names are ignored)."""
    errors = []
    for name, value in parameters.items():
        if name in PARAMETER_CHECKS:
            try:
                checked(name, value)
            except ValueError as error:
                errors.append(str(error))
    return errors
