"""Functions of observations that a user gives as code or as an ONNX model: target policies, Q models, critics.

A spec names one of::

    target.py:policy          a function in a Python file
    mypackage.policies:greedy a function in an importable module
    model.onnx                an ONNX model with one input [batch, d] and one output (needs onnxruntime)

and :func:`load_linear_softmax` reads a linear-softmax policy file ``{"kind": "linear-softmax", "weights": [[...],
...], "bias": [...]}`` (one row of weights per action): ``pi(a | o) = softmax(W o + b)``, which compiled kernels can
also run themselves (:attr:`ObservationFunction.linear`).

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
import json
import math
import os
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from mcrl._core.errors import McrlInputError, first_line
from mcrl._core.files import RepeatedKeyError, parsed_json

__all__ = ["FUNCTION_SPEC_HELP", "LINEAR_SOFTMAX_KIND", "ObservationFunction", "is_function_spec",
           "is_linear_softmax_file", "load_function", "load_linear_softmax", "softmax"]

FUNCTION_SPEC_HELP = "FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx"

ROLES = ("target", "policy", "q-model", "critic")
"""The words messages use for what a function is."""

LINEAR_SOFTMAX_KIND = "linear-softmax"
"""The ``"kind"`` of a linear-softmax policy file."""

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
        kind: ``"code"``, ``"onnx"`` or ``"linear-softmax"``.
        input_dim: the feature dimension ``d`` an ONNX model or a linear-softmax file declares (if static); None for
            code and dynamic ``d``.
        linear: for a linear-softmax policy, its ``(weights float64 [k, d], bias float64 [k])`` (read-only), so
            that a compiled kernel can compute ``softmax(weights @ o + bias)`` itself; None otherwise.
    """

    name: str
    kind: str
    input_dim: int | None
    _evaluate: Callable[[np.ndarray], np.ndarray] = field(repr=False)
    linear: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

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
    form ``X.py:NAME`` or ``dotted.module:NAME``, or is a linear-softmax ``.json`` file), as opposed to a built-in
    policy name or a table policy file. A bare ``X.py`` counts as code too, so that :func:`load_function` can say the
    function name is missing."""
    if not isinstance(spec, str):
        return False
    text = spec.strip()
    if text.lower().endswith((".onnx", ".py")) or is_linear_softmax_file(text):
        return True
    source, colon, _ = text.rpartition(":")
    return bool(colon) and (source.lower().endswith(".py") or _DOTTED_MODULE_NAME.fullmatch(source) is not None)


def load_function(spec: str, *, role: str = "target") -> ObservationFunction:
    """The function ``spec`` names (``FILE.py:FUNCTION``, ``package.module:FUNCTION``, ``MODEL.onnx``, or a
    linear-softmax policy file ``policy.json``, :func:`load_linear_softmax`).

    ``role`` (``"target"``, ``"policy"``, ``"q-model"`` or ``"critic"``) is the word messages use. Raises
    McrlInputError, one line naming the role and the spec, if the file or module is missing, does not import, has no
    such function, or the ONNX model is unreadable or not ``[batch, d] -> one output``.

    Args:
        spec: the string above; McrlInputError for a non-string or a spec of none of these forms.
        role: the word messages use; ValueError (a caller's bug, not McrlInputError) for another.

    Returns:
        An :class:`ObservationFunction` of float64 ``[n, d]`` observations.
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if not isinstance(spec, str) or not is_function_spec(spec):
        raise McrlInputError(f"{role} {spec!r} is neither code nor a model: use {FUNCTION_SPEC_HELP}")
    name = spec.strip()
    if is_linear_softmax_file(name):
        return load_linear_softmax(name, role=role)
    if name.lower().endswith(".onnx"):
        return load_onnx_function(name, role)
    source, _, function_name = name.rpartition(":")
    if not source:
        raise McrlInputError(f"{role} {name}: name the function too, as {name}:FUNCTION")
    if not function_name.isidentifier():
        raise McrlInputError(f"{role} {name}: {function_name!r} is not a function name; use {FUNCTION_SPEC_HELP}")
    if source.lower().endswith(".py"):
        module = import_file(Path(source), name, role)
    elif Path(source).is_file() or looks_like_a_file(source):  # t.txt:policy: a file's name, not a module's
        problem = "is not a .py file" if Path(source).is_file() else "is no such file (and names a file, not a module)"
        raise McrlInputError(f"{role} {name}: {source} {problem}; code is given as {FUNCTION_SPEC_HELP}")
    else:  # a module or package, importable (a package's folder in the current one included)
        module = import_module(source, name, role)
    function = module_function(module, source, function_name, name, role)
    return ObservationFunction(name, "code", None, lambda observations: call_code(function, observations, name, role))


# -------------------------------------------------------------------------------------------------- linear softmax


def is_linear_softmax_file(spec: str) -> bool:
    """Whether ``spec`` is the path of a ``.json`` file holding a JSON object with a ``"kind"`` (a linear-softmax
    file, or one meant to be: ``"kind": "linear"`` is then refused as such, not read as a policy table). False for
    anything else (no such file, unreadable or invalid JSON, not a string); never raises."""
    try:
        if not isinstance(spec, str | os.PathLike):
            return False
        path = Path(spec)
        if path.suffix.lower() != ".json" or not path.is_file():
            return False
        document = json.loads(path.read_text(encoding="utf-8"))
        return isinstance(document, dict) and "kind" in document
    except Exception:  # anything at all: this only asks whether the file is one
        return False


def load_linear_softmax(path, *, role: str = "policy") -> ObservationFunction:
    """The linear-softmax policy of the JSON file ``path``: ``{"kind": "linear-softmax", "weights": [[w_00, ...,
    w_0(d-1)], ...] (one row per action), "bias": [b_0, ..., b_(k-1)]}``.

    Returns an :class:`ObservationFunction` (``kind="linear-softmax"``, ``input_dim = d``) computing the action
    probabilities ``softmax(observations @ weights.T + bias)`` (float64 ``[n, k]``), with ``linear = (weights,
    bias)``. The file is read as JSON and nothing else. McrlInputError, one line naming ``role``, the file and the
    problem, unless the weights are a rectangular ``k x d`` array of finite numbers (``k, d >= 1``) and the bias
    ``k`` finite numbers.
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    name = os.fspath(path)
    weights, bias = read_linear_softmax(Path(name), f"{role} {name}")
    k, d = weights.shape

    def evaluate(observations: np.ndarray) -> np.ndarray:
        if observations.shape[1] != d:
            raise McrlInputError(f"{role} {name}: the policy takes observations of dimension {d}, these have "
                                 f"dimension {observations.shape[1]}")
        return softmax(observations @ weights.T + bias)

    return ObservationFunction(name, LINEAR_SOFTMAX_KIND, d, evaluate, linear=(weights, bias))


def read_linear_softmax(path: Path, label: str) -> tuple[np.ndarray, np.ndarray]:
    """``(weights [k, d], bias [k])`` of a linear-softmax file, read-only float64; ``label`` starts every message."""
    if not path.is_file():
        raise McrlInputError(f"{label}: no such file {path}")
    try:
        document = parsed_json(path.read_text(encoding="utf-8"))
    except RepeatedKeyError as error:
        raise McrlInputError(f"{label}: {error}") from None
    except UnicodeDecodeError:
        raise McrlInputError(f"{label}: not a JSON file (it is not UTF-8 text)") from None
    except json.JSONDecodeError as error:
        raise McrlInputError(f"{label}: not valid JSON ({error.msg} at line {error.lineno} column "
                             f"{error.colno})") from None
    except (OSError, RecursionError) as error:
        raise McrlInputError(f"{label}: cannot be read ({exception_text(error)})") from None
    if not isinstance(document, dict):
        raise McrlInputError(f"{label}: the file must hold a JSON object, it holds {json_type(document)}")
    if "kind" not in document:
        raise McrlInputError(f'{label}: no "kind"; a linear-softmax policy file has "kind": "{LINEAR_SOFTMAX_KIND}"')
    if document["kind"] != LINEAR_SOFTMAX_KIND:
        raise McrlInputError(f'{label}: "kind" is {json.dumps(document["kind"])}, not "{LINEAR_SOFTMAX_KIND}"')
    unknown = sorted(set(document) - {"kind", "weights", "bias"})
    if unknown:
        raise McrlInputError(f'{label}: unknown key {json.dumps(unknown[0])}; a linear-softmax file has "kind", '
                             '"weights" and "bias"')
    for key in ("weights", "bias"):
        if key not in document:
            raise McrlInputError(f'{label}: no "{key}" (a linear-softmax file has "weights", one row of numbers per '
                                 'action, and "bias", one number per action)')
    rows = document["weights"]
    if rows == []:
        raise McrlInputError(f'{label}: "weights" is empty; it needs one row of numbers per action')
    if not isinstance(rows, list):
        raise McrlInputError(f'{label}: "weights" must be a non-empty list of rows (one per action), got '
                             f"{json_type(rows)}")
    for i, row in enumerate(rows):
        if not isinstance(row, list) or not row:
            raise McrlInputError(f'{label}: "weights" row {i} must be a non-empty list of numbers, got '
                                 f"{'an empty array' if row == [] else json_type(row)}")
        if len(row) != len(rows[0]):
            raise McrlInputError(f'{label}: "weights" is ragged: row 0 has {len(rows[0])} numbers, row {i} has '
                                 f"{len(row)}")
    weights = np.array([[finite_number(v, f'"weights" row {i} entry {j}', label) for j, v in enumerate(row)]
                        for i, row in enumerate(rows)], dtype=np.float64)
    if not isinstance(document["bias"], list):
        raise McrlInputError(f'{label}: "bias" must be a list of numbers (one per action), got '
                             f'{json_type(document["bias"])}')
    bias = np.array([finite_number(v, f'"bias" entry {j}', label) for j, v in enumerate(document["bias"])],
                    dtype=np.float64)
    if len(bias) != len(weights):
        raise McrlInputError(f'{label}: "bias" has {len(bias)} number{"" if len(bias) == 1 else "s"}, but '
                             f'"weights" has {len(weights)} row{"" if len(weights) == 1 else "s"} (one per action)')
    weights.flags.writeable = False
    bias.flags.writeable = False
    return weights, bias


LOGIT_PART_LIMIT = 1e100
"""The largest ``|w|`` or ``|b|`` of a linear-softmax file: past it ``w . obs + b`` overflows float64 on ordinary
observations, and a softmax of infinite logits is NaN."""


def finite_number(value: Any, where: str, label: str) -> float:
    """``value`` as a float; McrlInputError unless it is a finite JSON number (not a boolean) within
    :data:`LOGIT_PART_LIMIT`."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise McrlInputError(f"{label}: {where} is {json.dumps(value)[:40]}, not a number")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise McrlInputError(f"{label}: {where} is {value if isinstance(value, float) else 'too large'}, not a "
                             "finite number")
    if abs(number) > LOGIT_PART_LIMIT:
        raise McrlInputError(f"{label}: {where} is {number:g}, beyond +-{LOGIT_PART_LIMIT:g}, where the logits "
                             "overflow float64")
    return number


def json_type(value: Any) -> str:
    """What a parsed JSON value is, for messages: ``"an object"``, ``"an array"``, ``"a string"``, ``"a number"``,
    ``"a boolean"`` or ``"null"``."""
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, bool):
        return "a boolean"
    if value is None:
        return "null"
    return "a number"


# ------------------------------------------------------------------------------------------------------------ code


FILE_SUFFIXES = ("pyc", "pyo", "txt", "json", "jsonl", "csv", "parquet", "npz", "npy", "onnx", "pkl", "so")
"""The last part of ``X.SUFFIX:NAME`` that makes it a file's name: ``ghost.txt:policy`` imported module ``txt`` of
package ``ghost`` (running ``ghost.py``) when no such file existed."""


def looks_like_a_file(source: str) -> bool:
    return source.rpartition(".")[2].lower() in FILE_SUFFIXES and "." in source


def import_file(path: Path, spec: str, role: str) -> ModuleType:
    """The module the Python file ``path`` defines, executed under a private module name that stays in
    ``sys.modules``. The file's folder is on ``sys.path`` only while it runs, so that it can import its neighbours;
    the neighbours it imported are then taken out of ``sys.modules`` (the file keeps them), so that another file's
    ``import helper`` finds its own ``helper.py``, not this one's."""
    if not path.is_file():
        raise McrlInputError(f"{role} {spec}: {path} is a folder, not a .py file" if path.is_dir() else
                             f"{role} {spec}: no such file {path}")
    module_name = f"_mcrl_user_code_{next(_USER_MODULE_NUMBERS)}_{_NON_IDENTIFIER.sub('_', path.stem)}"
    loader = importlib.machinery.SourceFileLoader(module_name, str(path))
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(module_name, loader))
    folder = str(path.resolve().parent)
    sys.modules[module_name] = module
    sys.path.insert(0, folder)
    before = set(sys.modules)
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
        for name in set(sys.modules) - before:
            if in_folder(getattr(sys.modules[name], "__file__", None), folder):
                del sys.modules[name]
    return module


def in_folder(file: str | None, folder: str) -> bool:
    """Whether the module file ``file`` lies in ``folder`` or below it."""
    if file is None:
        return False
    try:
        return Path(file).resolve().is_relative_to(folder)
    except (OSError, ValueError):
        return False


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
        raise McrlInputError(f"{role} {spec}: {path} is a folder, not a model file" if path.is_dir() else
                             f"{role} {spec}: no such file {path}")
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
    if isinstance(model_input.shape[0], int):
        raise McrlInputError(f"{role} {spec}: the model's input {model_input.name!r} has a fixed batch size of "
                             f"{model_input.shape[0]} (shape {model_input.shape}); mcrl calls it on blocks of any "
                             "number of rows: export it with a dynamic first axis (torch.onnx.export's dynamic_axes)")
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
    with np.errstate(invalid="ignore", over="ignore"):  # logits of +-1e308: their difference overflows to -inf, e^ 0
        exponentials = np.exp(logits - logits.max(axis=-1, keepdims=True))
        return exponentials / exponentials.sum(axis=-1, keepdims=True)


# -------------------------------------------------------------------------------------------------------- messages


def exception_text(error: BaseException, context: str = "") -> str:
    """``"TypeName<context>: first line of message"``, or ``"TypeName<context>"`` for an exception without one."""
    message = first_line(error)
    return f"{type(error).__name__}{context}: {message}" if message else f"{type(error).__name__}{context}"


def syntax_error_text(error: SyntaxError) -> str:
    """``"syntax error in FILE line N: message"`` (the file is the one at fault, which may be one it imports)."""
    return f"syntax error in {error.filename} line {error.lineno}: {error.msg}"
