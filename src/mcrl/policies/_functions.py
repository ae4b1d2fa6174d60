"""Functions of observations that a user gives as code or as an ONNX model: target policies, Q models, critics.

A spec names one of::

    target.py:policy          a function in a Python file
    mypackage.policies:greedy a function in an importable module
    model.onnx                an ONNX model with one input [batch, d] and one output (needs onnxruntime)

The function is called once on a whole float64 array of observations ``[n, d]`` and returns an array whose rows
belong to the observations (action probabilities, logits or action values ``[n, k]``). Only the file or module the
user names is executed; nothing is unpickled or evaluated. Every failure, while loading or when called, is one
:class:`~mcrl.McrlInputError` line that names the role and the spec.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import itertools
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from mcrl._core.errors import McrlInputError

__all__ = ["FUNCTION_SPEC_HELP", "ObservationFunction", "is_function_spec", "load_function", "softmax"]

FUNCTION_SPEC_HELP = "FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx"

ROLES = ("target", "policy", "q-model", "critic")
"""The words messages use for what a function is."""

ONNX_INPUT_TYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64}
"""The element types an ONNX model's input may declare, and the NumPy type its observations are fed in."""

_DOTTED_MODULE_NAME = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
_NON_IDENTIFIER = re.compile(r"\W")
_USER_MODULE_NUMBERS = itertools.count()


@dataclass(frozen=True, eq=False)
class ObservationFunction:
    """A user's function of observations, loaded by :func:`load_function`.

    Attributes:
        name: the spec as the user gave it (``"target.py:policy"``); every message names it.
        kind: ``"code"`` or ``"onnx"``.
        input_dim: the feature dimension ``d`` an ONNX model declares, if static; None for code and dynamic ``d``.
    """

    name: str
    kind: str
    input_dim: int | None
    _evaluate: Callable[[np.ndarray], np.ndarray] = field(repr=False)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """The function's output on float64 ``observations [n, d]``, as a float64 array (``[n, k]`` for a policy
        or a Q model). The function is called once on the whole array, which it receives read-only."""
        return self._evaluate(observation_array(observations))

    @classmethod
    def of_callable(cls, function: Callable, name: str | None = None, *, role: str = "target") -> ObservationFunction:
        """A Python callable given through the API (``load_for_evaluation(path, target=my_policy)``), with the
        same contract and messages as a loaded one; ``name`` defaults to the callable's ``__name__``."""
        if isinstance(function, ObservationFunction):
            return function
        label = name or getattr(function, "__name__", role)
        return cls(label, "code", None, lambda observations: call_code(function, observations, label, role))


def is_function_spec(spec: str) -> bool:
    """Whether a ``--target``/``--policy``/``--q-model`` string names code or a model (ends in ``.onnx``, or has the
    form ``X.py:NAME`` or ``dotted.module:NAME``), as opposed to a built-in policy name or a .json/.parquet policy
    file. A bare ``X.py`` counts as code too, so that :func:`load_function` can say the function name is missing."""
    if not isinstance(spec, str):
        return False
    text = spec.strip()
    if text.lower().endswith((".onnx", ".py")):
        return True
    source, colon, _ = text.rpartition(":")
    return bool(colon) and (source.lower().endswith(".py") or _DOTTED_MODULE_NAME.fullmatch(source) is not None)


def load_function(spec: str, *, role: str = "target") -> ObservationFunction:
    """The function ``spec`` names (``FILE.py:FUNCTION``, ``package.module:FUNCTION`` or ``MODEL.onnx``).

    ``role`` (``"target"``, ``"policy"``, ``"q-model"`` or ``"critic"``) is the word messages use. Raises
    McrlInputError, one line naming the role and the spec, if the file or module is missing, does not import, has no
    such function, or the ONNX model is unreadable or not ``[batch, d] -> one output``.
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if not isinstance(spec, str) or not is_function_spec(spec):
        raise McrlInputError(f"{role} {spec!r} is neither code nor a model: use {FUNCTION_SPEC_HELP}")
    name = spec.strip()
    if name.lower().endswith(".onnx"):
        return load_onnx_function(name, role)
    source, _, function_name = name.rpartition(":")
    if not source:
        raise McrlInputError(f"{role} {name}: name the function too, as {name}:FUNCTION")
    if not function_name.isidentifier():
        raise McrlInputError(f"{role} {name}: {function_name!r} is not a function name; use {FUNCTION_SPEC_HELP}")
    if source.lower().endswith(".py"):
        module = import_file(Path(source), name, role)
    else:
        module = import_module(source, name, role)
    function = module_function(module, source, function_name, name, role)
    return ObservationFunction(name, "code", None, lambda observations: call_code(function, observations, name, role))


# ------------------------------------------------------------------------------------------------------------ code


def import_file(path: Path, spec: str, role: str) -> ModuleType:
    """The module the Python file ``path`` defines, executed under a private module name that stays in
    ``sys.modules``. The file's folder is on ``sys.path`` only while it runs, so that it can import its neighbours."""
    if not path.is_file():
        raise McrlInputError(f"{role} {spec}: no such file {path}")
    module_name = f"_mcrl_user_code_{next(_USER_MODULE_NUMBERS)}_{_NON_IDENTIFIER.sub('_', path.stem)}"
    loader = importlib.machinery.SourceFileLoader(module_name, str(path))
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(module_name, loader))
    folder = str(path.resolve().parent)
    sys.modules[module_name] = module
    sys.path.insert(0, folder)
    try:
        loader.exec_module(module)
    except SyntaxError as error:
        del sys.modules[module_name]
        raise McrlInputError(f"{role} {spec}: {syntax_error_text(error)}") from None
    except (Exception, SystemExit) as error:
        del sys.modules[module_name]
        raise McrlInputError(f"{role} {spec} raised {exception_text(error, ' while importing')}") from None
    finally:
        if folder in sys.path:  # the user's code may have taken it out itself
            sys.path.remove(folder)
    return module


def import_module(module_name: str, spec: str, role: str) -> ModuleType:
    """The importable module ``module_name`` (``mypackage.policies``)."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name is not None and (module_name == error.name or module_name.startswith(f"{error.name}.")):
            raise McrlInputError(f"{role} {spec}: no module named {error.name!r}") from None
        raise McrlInputError(f"{role} {spec} raised {exception_text(error, ' while importing')}") from None
    except SyntaxError as error:
        raise McrlInputError(f"{role} {spec}: {syntax_error_text(error)}") from None
    except (Exception, SystemExit) as error:
        raise McrlInputError(f"{role} {spec} raised {exception_text(error, ' while importing')}") from None


def module_function(module: ModuleType, source: str, function_name: str, spec: str, role: str) -> Callable:
    """The callable ``module.function_name``; ``source`` is the file or module as the spec names it."""
    if not hasattr(module, function_name):
        defined = public_functions(module)
        listing = f"it defines: {', '.join(defined)}" if defined else "it defines no public function"
        raise McrlInputError(f"{role} {spec}: {source} has no function {function_name!r} ({listing})")
    function = getattr(module, function_name)
    if not callable(function):
        raise McrlInputError(f"{role} {spec}: {function_name} in {source} is not callable (it is of type "
                             f"{type(function).__name__})")
    return function


def public_functions(module: ModuleType) -> list[str]:
    """The names of the public callables ``module`` defines itself (not those it imports), sorted."""
    return sorted(name for name, value in vars(module).items()
                  if not name.startswith("_") and callable(value)
                  and getattr(value, "__module__", None) == module.__name__)


def call_code(function: Callable, observations: np.ndarray, spec: str, role: str) -> np.ndarray:
    """``function(observations)`` as a float64 array; what the user's code raises becomes one McrlInputError line."""
    try:
        output = function(observations)
    except (Exception, SystemExit) as error:
        raise McrlInputError(f"{role} {spec} raised {exception_text(error)}") from None
    return float_output(output, spec, role)


# ------------------------------------------------------------------------------------------------------------ ONNX


def load_onnx_function(spec: str, role: str) -> ObservationFunction:
    """The ONNX model file ``spec``: one float input ``[batch, d]`` and one output, run by onnxruntime on the CPU."""
    path = Path(spec)
    if not path.is_file():
        raise McrlInputError(f"{role} {spec}: no such file {path}")
    onnxruntime = import_onnxruntime(spec, role)
    options = onnxruntime.SessionOptions()
    options.log_severity_level = 3  # errors only: onnxruntime's warnings would be printed past the CLI
    try:
        # The CPU alone, so that a model gives the same numbers on every machine.
        session = onnxruntime.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as error:
        raise McrlInputError(f"{role} {spec}: not a readable ONNX model ({first_line(error)})") from None
    model_input = single_input(session, spec, role)
    input_type = ONNX_INPUT_TYPES[model_input.type]
    input_dim = model_input.shape[1] if isinstance(model_input.shape[1], int) else None

    def evaluate(observations: np.ndarray) -> np.ndarray:
        return run_onnx(session, model_input.name, input_type, input_dim, observations, spec, role)

    return ObservationFunction(spec, "onnx", input_dim, evaluate)


def import_onnxruntime(spec: str, role: str) -> ModuleType:
    """onnxruntime, imported only when a model is named (``import mcrl.policies`` does not import it)."""
    try:
        import onnxruntime
    except ImportError as error:
        if error.name == "onnxruntime":
            raise McrlInputError(f"{role} {spec} needs onnxruntime: pip install 'mcrl[onnx]'") from None
        raise McrlInputError(f"{role} {spec}: onnxruntime does not import ({first_line(error)})") from None
    return onnxruntime


def single_input(session: Any, spec: str, role: str) -> Any:
    """The one input of an onnxruntime session, checked to be float or double of shape ``[batch, d]``; the session
    must have one output too."""
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1:
        raise McrlInputError(f"{role} {spec}: the model must have one input (observations [batch, d]), "
                             f"it has {len(inputs)}")
    if len(outputs) != 1:
        raise McrlInputError(f"{role} {spec}: the model must have one output, it has {len(outputs)}")
    model_input = inputs[0]
    if model_input.type not in ONNX_INPUT_TYPES:
        raise McrlInputError(f"{role} {spec}: the model's input {model_input.name!r} is {model_input.type}; "
                             f"it must be {' or '.join(ONNX_INPUT_TYPES)}")
    if len(model_input.shape) != 2:
        raise McrlInputError(f"{role} {spec}: the model's input {model_input.name!r} has shape {model_input.shape}; "
                             "it must be [batch, d]")
    return model_input


def run_onnx(session: Any, input_name: str, input_type: type, input_dim: int | None, observations: np.ndarray,
             spec: str, role: str) -> np.ndarray:
    """The model's one output on ``observations [n, d]`` (fed as ``input_type``), as a float64 array."""
    if input_dim is not None and observations.shape[1] != input_dim:
        raise McrlInputError(f"{role} {spec}: the model takes observations of dimension {input_dim}, "
                             f"these have dimension {observations.shape[1]}")
    try:
        (output,) = session.run(None, {input_name: observations.astype(input_type, copy=False)})
    except Exception as error:
        raise McrlInputError(f"{role} {spec} raised {exception_text(error)}") from None
    return float_output(output, spec, role)


# ------------------------------------------------------------------------------------------------------ arrays


def observation_array(observations: np.ndarray) -> np.ndarray:
    """``observations`` as a read-only C-contiguous float64 ``[n, d]`` array (a view when it already is one), so
    that a user's function cannot change the caller's data."""
    array = np.ascontiguousarray(observations, dtype=np.float64)
    if array.ndim != 2:
        raise ValueError(f"observations must be a [n, d] array, got shape {array.shape}")
    view = array.view()
    view.flags.writeable = False
    return view


def float_output(output: Any, spec: str, role: str) -> np.ndarray:
    """``output`` as a float64 array; McrlInputError if it is not numbers (None, strings, objects, ragged rows)."""
    try:
        array = np.asarray(output)
    except Exception as error:
        raise McrlInputError(f"{role} {spec} returned a {type(output).__name__} that is not an array of numbers "
                             f"({first_line(error)})") from None
    if array.dtype.kind not in "biuf":
        what = "None" if output is None else f"a {type(output).__name__} of {array.dtype}"
        raise McrlInputError(f"{role} {spec} returned {what}, not an array of numbers")
    return array.astype(np.float64, copy=False)


def softmax(logits: np.ndarray) -> np.ndarray:
    """Row-wise softmax of ``logits [n, k]``: float64 probabilities ``[n, k]``, each row summing to 1.

    Stable for large logits (the row maximum is subtracted first). A row with a NaN or +inf logit, or with every
    logit -inf, gives a row of NaN, without a warning.
    """
    logits = np.asarray(logits, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        exponentials = np.exp(logits - logits.max(axis=-1, keepdims=True))
        return exponentials / exponentials.sum(axis=-1, keepdims=True)


# -------------------------------------------------------------------------------------------------------- messages


def first_line(error: BaseException) -> str:
    """The first non-blank line of an exception's message, or "" if it has none."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else ""


def exception_text(error: BaseException, context: str = "") -> str:
    """``"TypeName<context>: first line of message"``, or ``"TypeName<context>"`` for an exception without one."""
    message = first_line(error)
    return f"{type(error).__name__}{context}: {message}" if message else f"{type(error).__name__}{context}"


def syntax_error_text(error: SyntaxError) -> str:
    """``"syntax error in FILE line N: message"`` (the file is the one at fault, which may be one it imports)."""
    return f"syntax error in {error.filename} line {error.lineno}: {error.msg}"
