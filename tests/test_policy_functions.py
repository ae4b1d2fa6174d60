"""Functions of observations given as code (FILE.py:FUNCTION, package.module:FUNCTION) or as ONNX models."""

import subprocess
import sys
import textwrap
import types
import warnings

import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl.policies import ObservationFunction, load_function
from mcrl.policies._functions import FUNCTION_SPEC_HELP, is_function_spec, softmax

WEIGHTS = np.array([[0.5, -1.0, 2.0], [1.5, 0.25, -0.5], [-2.0, 1.0, 0.0], [0.75, 0.5, 1.25]])
BIAS = np.array([0.1, -0.2, 0.3])
OBSERVATIONS = np.linspace(-2.0, 3.0, 20).reshape(5, 4)

SOFTMAX_POLICY = f"""
import numpy as np
import mcrl_test_call_recorder as recorder

WEIGHTS = np.array({WEIGHTS.tolist()})
BIAS = np.array({BIAS.tolist()})


def policy(observations):
    recorder.CALLS.append(observations.shape)
    logits = observations @ WEIGHTS + BIAS
    exponentials = np.exp(logits - logits.max(axis=1, keepdims=True))
    return exponentials / exponentials.sum(axis=1, keepdims=True)
"""


def numpy_policy(observations: np.ndarray) -> np.ndarray:
    logits = observations @ WEIGHTS + BIAS
    exponentials = np.exp(logits - logits.max(axis=1, keepdims=True))
    return exponentials / exponentials.sum(axis=1, keepdims=True)


@pytest.fixture
def calls(monkeypatch) -> list:
    """The shapes the user's code in SOFTMAX_POLICY is called with, one entry per call."""
    recorder = types.ModuleType("mcrl_test_call_recorder")
    recorder.CALLS = []
    monkeypatch.setitem(sys.modules, "mcrl_test_call_recorder", recorder)
    return recorder.CALLS


def write(path, source: str) -> str:
    path.write_text(textwrap.dedent(source))
    return str(path)


def load_error(spec: str, role: str = "target") -> str:
    with pytest.raises(McrlInputError) as caught:
        load_function(spec, role=role)
    message = str(caught.value)
    assert "\n" not in message
    return message


def call_error(function: ObservationFunction, observations=OBSERVATIONS) -> str:
    with pytest.raises(McrlInputError) as caught:
        function(observations)
    message = str(caught.value)
    assert "\n" not in message
    return message


# ------------------------------------------------------------------------------------------------------ spec forms


@pytest.mark.parametrize("spec", ["target.py:policy", "dir/sub dir/t.py:greedy", "mypkg.policies:greedy",
                                  "module:f", "model.onnx", "models/Q.ONNX", "target.py"])
def test_code_and_models_are_function_specs(spec):
    assert is_function_spec(spec)


@pytest.mark.parametrize("spec", ["uniform", "random", "stick20", "policy.json", "logs/policy.parquet",
                                  "my-module:f", ":f", ""])
def test_builtins_and_policy_files_are_not_function_specs(spec):
    assert not is_function_spec(spec)


@pytest.mark.parametrize("spec", ["policy.json", "uniform", "my-module:f"])
def test_other_forms_are_refused_naming_the_accepted_ones(spec):
    message = load_error(spec, role="policy")
    assert message.startswith("policy ") and FUNCTION_SPEC_HELP in message


def test_a_file_without_a_function_name_asks_for_one(tmp_path):
    path = write(tmp_path / "target.py", SOFTMAX_POLICY)
    assert f"{path}:FUNCTION" in load_error(path)
    assert "not a function name" in load_error(f"{path}:1st")


# ------------------------------------------------------------------------------------------------------------ code


def test_a_file_function_gives_the_numpy_result_with_one_call_per_call(tmp_path, calls):
    spec = f"{write(tmp_path / 'target.py', SOFTMAX_POLICY)}:policy"
    function = load_function(spec)
    assert (function.name, function.kind, function.input_dim) == (spec, "code", None)

    probabilities = function(OBSERVATIONS)
    assert probabilities.dtype == np.float64
    np.testing.assert_array_equal(probabilities, numpy_policy(OBSERVATIONS))
    assert calls == [(5, 4)]
    function(OBSERVATIONS[:2])
    assert calls == [(5, 4), (2, 4)]


def test_a_file_function_receives_float64_read_only_observations(tmp_path):
    path = write(tmp_path / "mutating.py", "def policy(x):\n    x += 1\n    return x\n")
    observations = np.zeros((3, 2), dtype=np.float32)
    message = call_error(load_function(f"{path}:policy"), observations)
    assert "read-only" in message
    assert not observations.any()


def test_a_file_can_import_its_neighbours_without_staying_on_sys_path(tmp_path):
    write(tmp_path / "mcrl_test_helpers.py", "def double(x):\n    return 2 * x\n")
    path = write(tmp_path / "target.py", "from mcrl_test_helpers import double\n\ndef q(x):\n    return double(x)\n")
    try:
        function = load_function(f"{path}:q", role="q-model")
        np.testing.assert_array_equal(function(OBSERVATIONS), 2 * OBSERVATIONS)
        assert str(tmp_path) not in sys.path
    finally:
        sys.modules.pop("mcrl_test_helpers", None)


def test_two_files_each_import_their_own_neighbour_of_one_name(tmp_path):
    """Each folder's helper.py: the second file got the first one's from sys.modules (a DR estimate with another
    file's Q, silently)."""
    for folder, factor in (("a", 2), ("b", 3)):
        (tmp_path / folder).mkdir()
        write(tmp_path / folder / "mcrl_test_helper.py", f"FACTOR = {factor}\n")
        write(tmp_path / folder / "code.py",
              "import mcrl_test_helper\n\ndef f(x):\n    return mcrl_test_helper.FACTOR * x\n")
    first = load_function(f"{tmp_path / 'a' / 'code.py'}:f")
    second = load_function(f"{tmp_path / 'b' / 'code.py'}:f")
    np.testing.assert_array_equal(first(OBSERVATIONS), 2 * OBSERVATIONS)
    np.testing.assert_array_equal(second(OBSERVATIONS), 3 * OBSERVATIONS)
    assert "mcrl_test_helper" not in sys.modules


def test_a_missing_file_named_like_one_is_not_imported_as_a_module(tmp_path, monkeypatch):
    """``ghost.txt:policy`` without a ghost.txt imported module ``txt`` of package ``ghost``: ghost.py ran."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    write(tmp_path / "ghost.py", "import pathlib\npathlib.Path('ran').write_text('yes')\n")
    assert load_error("ghost.txt:policy") == (
        "target ghost.txt:policy: ghost.txt is no such file (and names a file, not a module); code is given as "
        "FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx")
    assert not (tmp_path / "ran").exists()


def test_a_package_in_the_current_folder_is_imported(tmp_path, monkeypatch):
    """Its folder exists, so it was refused as "not a .py file"."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "mcrl_test_package").mkdir()
    write(tmp_path / "mcrl_test_package" / "__init__.py", "def f(x):\n    return x + 1\n")
    try:
        np.testing.assert_array_equal(load_function("mcrl_test_package:f")(OBSERVATIONS), OBSERVATIONS + 1)
    finally:
        sys.modules.pop("mcrl_test_package", None)


def test_a_file_may_define_dataclasses(tmp_path):
    source = """
        from dataclasses import dataclass
        import numpy as np

        @dataclass
        class Linear:
            scale: float

            def __call__(self, x):
                return np.asarray(x) * self.scale

        policy = Linear(3.0)
    """
    function = load_function(f"{write(tmp_path / 'dc.py', source)}:policy")
    np.testing.assert_array_equal(function(OBSERVATIONS), 3.0 * OBSERVATIONS)


def test_a_module_function_is_imported_by_name(tmp_path, monkeypatch, calls):
    package = tmp_path / "mcrl_test_user_pkg"
    package.mkdir()
    write(package / "__init__.py", "")
    write(package / "policies.py", SOFTMAX_POLICY)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "mcrl_test_user_pkg", raising=False)
    monkeypatch.delitem(sys.modules, "mcrl_test_user_pkg.policies", raising=False)

    function = load_function("mcrl_test_user_pkg.policies:policy", role="policy")
    np.testing.assert_array_equal(function(OBSERVATIONS), numpy_policy(OBSERVATIONS))
    assert calls == [(5, 4)]
    assert function.kind == "code"


# ----------------------------------------------------------------------------------------------------- code errors


def test_a_missing_file_is_named(tmp_path):
    missing = tmp_path / "target.py"
    assert load_error(f"{missing}:policy") == f"target {missing}:policy: no such file {missing}"


def test_a_path_that_is_not_a_python_file_says_so(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "agent.txt").write_text("def policy(obs):\n    return obs\n")
    (tmp_path / "code.py").mkdir()
    (tmp_path / "model.onnx").mkdir()
    assert load_error("agent.txt:policy") == ("target agent.txt:policy: agent.txt is not a .py file; code is given as "
                                              "FILE.py:FUNCTION, package.module:FUNCTION or MODEL.onnx")
    folder = tmp_path / "code.py"
    assert load_error(f"{folder}:policy") == f"target {folder}:policy: {folder} is a folder, not a .py file"
    model = tmp_path / "model.onnx"
    assert load_error(str(model)) == f"target {model}: {model} is a folder, not a model file"


def test_a_syntax_error_names_the_file_and_line(tmp_path):
    path = write(tmp_path / "broken.py", "import numpy\n\ndef policy(x)\n    return x\n")
    message = load_error(f"{path}:policy")
    assert path in message and "line 3" in message and "syntax error" in message
    assert not [name for name in sys.modules if name.startswith("_mcrl_user_code_") and name.endswith("_broken")]


def test_an_import_that_raises_names_the_exception(tmp_path):
    path = write(tmp_path / "raising.py", "raise RuntimeError('no GPU here\\nsecond line')\n")
    assert load_error(f"{path}:policy", role="critic") == (
        f"critic {path}:policy raised RuntimeError while importing: no GPU here"
    )


def test_a_missing_function_lists_the_functions_defined(tmp_path):
    source = "import numpy as np\nfrom math import exp\n\ndef a(x): ...\ndef b(x): ...\nclass C: ...\n" \
             "def _private(x): ...\nLIMIT = 3\n"
    path = write(tmp_path / "target.py", source)
    message = load_error(f"{path}:polcy")
    assert message.endswith(f"{path} has no function 'polcy' (it defines: C, a, b)")


def test_a_file_defining_no_function_says_so(tmp_path):
    path = write(tmp_path / "empty.py", "LIMIT = 3\n")
    assert "it defines no public function" in load_error(f"{path}:policy")


def test_a_name_that_is_not_callable_is_refused(tmp_path):
    path = write(tmp_path / "target.py", "policy = [0.5, 0.5]\n")
    assert load_error(f"{path}:policy").endswith(f"policy in {path} is not callable (it is of type list)")


def test_a_missing_module_is_named():
    assert load_error("mcrl_no_such_package.policies:greedy") == (
        "target mcrl_no_such_package.policies:greedy: no module named 'mcrl_no_such_package'"
    )


def test_a_module_importing_a_missing_module_is_an_import_error(tmp_path, monkeypatch):
    write(tmp_path / "mcrl_test_needs_more.py", "import mcrl_no_such_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "mcrl_test_needs_more", raising=False)
    assert load_error("mcrl_test_needs_more:f") == (
        "target mcrl_test_needs_more:f raised ModuleNotFoundError while importing: "
        "No module named 'mcrl_no_such_dependency'"
    )


def test_a_function_that_raises_names_role_spec_type_and_message(tmp_path):
    path = write(tmp_path / "target.py", "def policy(x):\n    raise KeyError('obs_7')\n")
    function = load_function(f"{path}:policy", role="policy")
    assert call_error(function) == f"policy {path}:policy raised KeyError: 'obs_7'"


@pytest.mark.parametrize("returned, described", [
    ("None", "returned None"),
    ("'probabilities'", "returned a str of <U13"),
    ("[[0.5, 0.5], [1.0]]", "returned a list that is not an array of numbers"),
    ("np.array([1j, 2j])", "returned a ndarray of complex128"),
])
def test_output_that_is_not_numbers_is_refused(tmp_path, returned, described):
    path = write(tmp_path / "target.py", f"import numpy as np\n\ndef policy(x):\n    return {returned}\n")
    message = call_error(load_function(f"{path}:policy"))
    assert message.startswith(f"target {path}:policy {described}")


def test_integer_and_list_outputs_become_float64(tmp_path):
    path = write(tmp_path / "target.py", "def policy(x):\n    return [[1, 0]] * len(x)\n")
    output = load_function(f"{path}:policy")(OBSERVATIONS)
    assert output.dtype == np.float64
    np.testing.assert_array_equal(output, np.tile([1.0, 0.0], (5, 1)))


# ------------------------------------------------------------------------------------------------------------ ONNX


def linear_softmax_model(path, element_type: str, n_inputs: int = 1, batch_dim=None, feature_dim=4) -> str:
    """An ONNX model: softmax(observations @ WEIGHTS + BIAS), opset 17, input [batch_dim, feature_dim]."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    tensor_type = {"float": TensorProto.FLOAT, "double": TensorProto.DOUBLE, "int64": TensorProto.INT64}[element_type]
    numpy_type = {"float": np.float32, "double": np.float64, "int64": np.int64}[element_type]
    input_names = ["observations", "extra"][:n_inputs]
    inputs = [helper.make_tensor_value_info(name, tensor_type, [batch_dim, feature_dim]) for name in input_names]
    nodes = [helper.make_node("MatMul", ["observations", "weights"], ["products"]),
             helper.make_node("Add", ["products", "bias"], ["logits"]),
             helper.make_node("Softmax", ["logits"], ["probabilities"], axis=1)]
    initializers = [numpy_helper.from_array(WEIGHTS.astype(numpy_type), "weights"),
                    numpy_helper.from_array(BIAS.astype(numpy_type), "bias")]
    output = helper.make_tensor_value_info("probabilities", tensor_type, [batch_dim, 3])
    graph = helper.make_graph(nodes, "linear_softmax", inputs, [output], initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return str(path)


def identity_model(path, tensor_type: str, shape: list, n_outputs: int = 1) -> str:
    """An ONNX model whose outputs are copies of its one input of type ``tensor_type`` and ``shape``."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    element = {"float": TensorProto.FLOAT, "int64": TensorProto.INT64}[tensor_type]
    output_names = [f"copy_{number}" for number in range(n_outputs)]
    nodes = [helper.make_node("Identity", ["observations"], [name]) for name in output_names]
    graph = helper.make_graph(nodes, "identity", [helper.make_tensor_value_info("observations", element, shape)],
                              [helper.make_tensor_value_info(name, element, shape) for name in output_names])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return str(path)


@pytest.fixture
def onnxruntime():
    return pytest.importorskip("onnxruntime")


def test_a_float32_model_gives_the_numpy_result(tmp_path, onnxruntime):
    spec = linear_softmax_model(tmp_path / "policy.onnx", "float")
    function = load_function(spec)
    assert (function.name, function.kind, function.input_dim) == (spec, "onnx", 4)
    probabilities = function(OBSERVATIONS)
    assert probabilities.dtype == np.float64 and probabilities.shape == (5, 3)
    np.testing.assert_allclose(probabilities, numpy_policy(OBSERVATIONS), rtol=0, atol=1e-6)


def test_a_float64_model_with_a_symbolic_batch_gives_the_numpy_result(tmp_path, onnxruntime):
    spec = linear_softmax_model(tmp_path / "policy64.onnx", "double", batch_dim="batch")
    function = load_function(spec, role="policy")
    assert function.input_dim == 4
    np.testing.assert_allclose(function(OBSERVATIONS), numpy_policy(OBSERVATIONS), rtol=0, atol=1e-12)


def test_a_dynamic_feature_dimension_is_not_recorded(tmp_path, onnxruntime):
    spec = linear_softmax_model(tmp_path / "dynamic.onnx", "double", feature_dim="d")
    assert load_function(spec).input_dim is None


def test_a_model_with_two_inputs_is_refused(tmp_path, onnxruntime):
    spec = linear_softmax_model(tmp_path / "two.onnx", "float", n_inputs=2)
    assert load_error(spec).endswith("the model must have one input (observations [batch, d]), it has 2")


def test_a_model_with_an_integer_input_is_refused(tmp_path, onnxruntime):
    spec = identity_model(tmp_path / "int.onnx", "int64", [None, 4])
    assert load_error(spec).endswith(
        "the model's input 'observations' is tensor(int64); it must be tensor(float) or tensor(double)"
    )


def test_a_model_with_two_outputs_is_refused(tmp_path, onnxruntime):
    spec = identity_model(tmp_path / "two_outputs.onnx", "float", [None, 4], n_outputs=2)
    assert load_error(spec).endswith("the model must have one output, it has 2")


def test_a_model_whose_input_is_not_a_matrix_is_refused(tmp_path, onnxruntime):
    spec = identity_model(tmp_path / "images.onnx", "float", [None, 2, 2])
    assert load_error(spec).endswith("has shape [None, 2, 2]; it must be [batch, d]")


def test_a_model_with_a_fixed_batch_size_is_refused_when_loaded(tmp_path, onnxruntime):
    spec = linear_softmax_model(tmp_path / "batch1.onnx", "float", batch_dim=1)
    assert load_error(spec).endswith("has a fixed batch size of 1 (shape [1, 4]); mcrl calls it on blocks of any "
                                     "number of rows: export it with a dynamic first axis (torch.onnx.export's "
                                     "dynamic_axes)")


def test_a_float32_output_becomes_float64(tmp_path, onnxruntime):
    spec = identity_model(tmp_path / "floats.onnx", "float", ["batch", 4])
    output = load_function(spec)(OBSERVATIONS)
    assert output.dtype == np.float64
    np.testing.assert_array_equal(output, OBSERVATIONS.astype(np.float32))


def test_a_garbage_file_is_refused(tmp_path, onnxruntime):
    path = tmp_path / "garbage.onnx"
    path.write_bytes(b"this is not a protobuf\n" * 10)
    message = load_error(str(path), role="q-model")
    assert message.startswith(f"q-model {path}: not a readable ONNX model (")


def test_a_missing_model_is_named(tmp_path):
    missing = tmp_path / "absent.onnx"
    assert load_error(str(missing)) == f"target {missing}: no such file {missing}"


def test_observations_of_the_wrong_dimension_are_refused_naming_both(tmp_path, onnxruntime):
    function = load_function(linear_softmax_model(tmp_path / "policy.onnx", "float"))
    message = call_error(function, OBSERVATIONS[:, :3])
    assert "dimension 4" in message and "dimension 3" in message


def test_a_model_without_onnxruntime_says_how_to_install_it(tmp_path, monkeypatch):
    path = tmp_path / "model.onnx"
    path.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # `import onnxruntime` now raises ImportError
    assert load_error(str(path)) == f"target {path} needs onnxruntime: pip install 'mcrl[onnx]'"


def test_importing_the_policies_does_not_import_onnxruntime(tmp_path):
    path = write(tmp_path / "target.py", "def policy(x):\n    return x\n")
    code = ("import sys, numpy, mcrl.policies\n"
            "from mcrl.policies import load_function\n"
            f"load_function({path + ':policy'!r})(numpy.zeros((2, 3)))\n"
            "print('onnxruntime' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


# --------------------------------------------------------------------------------------------------------- softmax


def test_softmax_rows_sum_to_one_and_match_the_formula():
    logits = np.array([[0.0, 1.0, 2.0], [-1.0, 0.5, 0.25], [3.0, 3.0, 3.0]])
    probabilities = softmax(logits)
    assert probabilities.dtype == np.float64
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, rtol=0, atol=1e-15)
    direct = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(probabilities, direct, rtol=1e-14, atol=0)


def test_softmax_is_stable_for_large_logits():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        probabilities = softmax(np.array([[1000.0, 1000.0], [1000.0, -1000.0], [1e308, -1e308]]))
    np.testing.assert_array_equal(probabilities, [[0.5, 0.5], [1.0, 0.0], [1.0, 0.0]])


def test_softmax_gives_nan_rows_for_nan_or_infinite_logits_without_a_warning():
    logits = np.array([[0.0, np.nan], [np.inf, 0.0], [0.0, np.log(3.0)], [-np.inf, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        probabilities = softmax(logits)
    assert np.isnan(probabilities[:2]).all()
    np.testing.assert_allclose(probabilities[2:], [[0.25, 0.75], [0.0, 1.0]], rtol=1e-15)
