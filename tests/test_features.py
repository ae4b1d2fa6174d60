"""Features for linear function approximation: hand-computed cases, the compiled kernels against their NumPy
twins, the spec parser and its one-line errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mcrl._core.errors import McrlInputError
from mcrl._core.spaces import StateSpace
from mcrl.features import (
    FEATURE_FORMS,
    FourierBasis,
    OneHot,
    PolynomialBasis,
    StateAggregation,
    TileCoding,
    dense_feature_table,
    feature_table,
    parse_features,
    table_bounds,
    table_observations,
)
from mcrl.features._tables import MAX_DENSE_ENTRIES, used_feature_table
from mcrl.features._tiles import mix64_reference

UNIT = {"low": [0.0], "high": [1.0]}
UNIT2 = {"low": [0.0, 0.0], "high": [1.0, 1.0]}
WALK = {"low": [0.0], "high": [1000.0]}  # the 1000-state walk's table bounds


def one_line_error(function, *args, **kwargs) -> str:
    with pytest.raises(McrlInputError) as info:
        function(*args, **kwargs)
    message = str(info.value)
    assert message and "\n" not in message
    return message


# ------------------------------------------------------------------------------------------- hand-computed cases


def test_aggregation_groups_consecutive_states():
    f = parse_features("aggregate:100", **WALK)
    assert isinstance(f, StateAggregation) and f.n_features == 10 and f.n_active == 1 and f.sparse
    states = np.array([0, 99, 100, 499, 999, -5, 1200], float)
    np.testing.assert_array_equal(f.active(states)[:, 0], [0, 0, 1, 4, 9, 0, 9])  # outside the bounds: clipped
    # 10 states in groups of 3: {0,1,2} {3,4,5} {6,7,8} {9}
    f = parse_features("aggregate:3", low=[0], high=[10])
    assert f.n_features == 4
    np.testing.assert_array_equal(f.active(np.arange(10.0))[:, 0], [0, 0, 0, 1, 1, 1, 2, 2, 2, 3])
    # vectors: cells 0.5 wide along each coordinate, first coordinate most significant
    f = parse_features("aggregate:0.5", **UNIT2)
    assert f.n_features == 4
    np.testing.assert_array_equal(f.active([[0.7, 0.2], [0.2, 0.7], [1.0, 1.0]])[:, 0], [2, 1, 3])
    assert f.spec == "aggregate:0.5" and parse_features("aggregate:100", **WALK).spec == "aggregate:100"


def test_onehot_is_the_table():
    space = StateSpace.tuple_of([3, 4], ["a", "b"], starts=[1, 0])
    low, high = table_bounds(space)
    np.testing.assert_array_equal(low, [1, 0])
    np.testing.assert_array_equal(high, [4, 4])
    f = parse_features("onehot", low=low, high=high)
    assert isinstance(f, OneHot) and f.n_features == 12
    np.testing.assert_array_equal(feature_table(f, space)[:, 0], np.arange(12))
    np.testing.assert_array_equal(dense_feature_table(f, space), np.eye(12))
    np.testing.assert_array_equal(table_observations(space)[5], [2, 1])  # flat index 5 = (1 + 1, 1)


def test_tile_indices_by_hand():
    # 4 tilings of 2 tiles over [0, 1]: width 0.5, tiling t shifted by t/4 of a tile; x = 0.3 is u = 0.6 tile widths
    # tiling t's tile is floor(0.6 + t/4) = 0, 0, 1, 1; each tiling has 3 tiles, so features 0, 3, 7, 10
    f = parse_features("tiles:4:2", **UNIT)
    assert isinstance(f, TileCoding) and f.n_features == 12 and f.n_active == 4
    np.testing.assert_array_equal(f.active([0.3]), [[0, 3, 7, 10]])
    # two coordinates: displacement (1, 3) in units of w / 4, taken mod one tile; 9 tiles per tiling
    # t=0: (0, 0) -> 0; t=1: (floor(0.85), floor(0.6 + 3/4)) = (0, 1) -> 9 + 1; t=2: (1, 1) -> 18 + 4;
    # t=3: (floor(1.35), floor(0.6 + 1/4)) = (1, 0) -> 27 + 3
    f = parse_features("tiles:4:2", **UNIT2)
    assert f.n_features == 36
    np.testing.assert_array_equal(f.active([[0.3, 0.3]]), [[0, 10, 22, 30]])


def test_tiles_on_the_walk_are_200_states_wide_offset_by_4():
    f = parse_features("tiles:50:5", **WALK)  # Figure 9.10's tiling
    active = f.active(np.arange(1000.0))
    assert active.shape == (1000, 50)
    # one feature per tiling, in that tiling's block of 6 tiles
    assert ((active // 6) == np.arange(50)).all()
    same = (active[:, None, :] == active[None, :, :]).sum(axis=2)
    assert same[0, 3] == 50 and same[3, 4] == 49  # offsets of 4 states: 0..3 share every tile, 4 moves one tiling
    assert same[0, 200] == 0 and same[100, 299] > 0  # no tile is wider than 200 states


def test_hashed_tiles_stay_in_range_and_agree_with_the_plain_index():
    plain = parse_features("tiles:8:4", **UNIT2)
    hashed = parse_features("tiles:8:4:64", **UNIT2)
    assert hashed.n_features == 64 and hashed.spec == "tiles:8:4:64"
    obs = np.random.default_rng(0).random((200, 2))
    a = hashed.active(obs)
    assert a.min() >= 0 and a.max() < 64
    np.testing.assert_array_equal(a, (mix64_reference(plain.active(obs)) % np.uint64(64)).astype(np.int64))
    # splitmix64's finaliser of 0 + golden gamma is 0xE220A8397B1DCDAF (its first output for seed 0)
    assert int(mix64_reference(np.array([0]))[0]) == 0xE220A8397B1DCDAF


def test_fourier_and_polynomial_values_by_hand():
    f = parse_features("fourier:3", **UNIT)
    assert isinstance(f, FourierBasis) and f.n_features == 4 and not f.sparse
    np.testing.assert_allclose(f.transform([1 / 3]), [[1.0, 0.5, -0.5, -1.0]], atol=1e-15)  # cos(pi i / 3)
    f = parse_features("fourier:2", **UNIT2)
    np.testing.assert_array_equal(f.coefficients, [[i, j] for i in range(3) for j in range(3)])
    row = f.transform([[0.25, 0.5]])[0]
    assert row[4] == pytest.approx(-math.sqrt(0.5))  # c = (1, 1): cos(pi 0.75)
    assert row[7] == pytest.approx(-1.0)  # c = (2, 1): cos(pi (0.5 + 0.5))
    f = parse_features("polynomial:2", low=[0.0, 0.0], high=[2.0, 2.0])
    assert isinstance(f, PolynomialBasis) and f.n_features == 9
    row = f.transform([[0.5, 1.0]])[0]  # s = (0.25, 0.5)
    assert row[0] == 1.0 and row[5] == pytest.approx(0.25 * 0.5 ** 2)  # c = (1, 2)
    assert row[8] == pytest.approx(0.25 ** 2 * 0.5 ** 2)
    # scaling: the walk's state 500 of [0, 1000) is s = 0.5
    assert parse_features("polynomial:1", **WALK).transform([500.0])[0, 1] == 0.5


# ------------------------------------------------------------------------------------ kernels and their twins


@pytest.mark.parametrize("spec", ["aggregate:0.3", "onehot", "tiles:8:3", "tiles:8:3:50", "polynomial:3",
                                  "fourier:4"])
@pytest.mark.parametrize("n_dims", [1, 2, 3])
def test_each_kernel_equals_its_numpy_twin(spec, n_dims):
    low, high = np.array([-1.0, 0.0, 2.0][:n_dims]), np.array([2.0, 4.0, 3.0][:n_dims])
    f = parse_features(spec, low=low, high=high)
    rng = np.random.default_rng(n_dims)
    obs = low + (high - low) * rng.uniform(-0.2, 1.2, (300, n_dims))  # some outside the bounds
    if spec == "onehot":
        obs = np.floor(obs)
    obs[0], obs[1] = low, high
    if f.sparse:
        np.testing.assert_array_equal(f.active_compiled(obs), f.active(obs))
        dense = f.transform(obs)
        np.testing.assert_array_equal(dense.sum(axis=1), f.n_active)
    else:
        np.testing.assert_allclose(f.transform_compiled(obs), f.transform(obs), rtol=1e-12, atol=1e-14)


# ------------------------------------------------------------------------------------------------ parse errors


@pytest.mark.parametrize("spec, reason", [
    ("bogus", "unknown kind 'bogus'"),
    ("tiles:8", "tiles takes 2 or 3 parameters, got 1"),
    ("tiles:0:4", "TILINGS must be an integer >= 1, got 0"),
    ("tiles:8:4:0", "HASH_SIZE must be an integer >= 1, got 0"),
    ("aggregate:-2", "SIZE must be a number > 0"),
    ("aggregate", "aggregate takes 1 parameter, got 0"),
    ("fourier:1.5", "ORDER must be an integer >= 0"),
    ("polynomial:2:3", "polynomial takes 1 parameter, got 2"),
    ("onehot:3", "onehot takes no parameters"),
    ("aggregate:1_0", "SIZE must be a number > 0, got '1_0'"),  # float() and int() take these: plain digits only
    ("aggregate:+5", "SIZE must be a number > 0, got '+5'"),
    ("tiles:+8:5", "TILINGS must be an integer >= 1, got '+8'"),
    ("tiles:\u0668:5", "TILINGS must be an integer >= 1, got '\u0668'"),  # ARABIC-INDIC DIGIT EIGHT
])
def test_bad_specs_name_the_spec_and_the_forms(spec, reason):
    message = one_line_error(parse_features, spec, **UNIT)
    assert message.startswith(f"feature spec {spec!r}: {reason}")
    assert message.endswith("valid forms: " + ", ".join(FEATURE_FORMS))


def test_bad_bounds_and_observations():
    assert "bounds of coordinate 1 must be finite with low < high" in one_line_error(
        parse_features, "fourier:2", low=[0, 1], high=[1, 1])
    assert "same length" in one_line_error(parse_features, "aggregate:1", low=[0, 0], high=[1])
    assert "whole number of table states" in one_line_error(parse_features, "onehot", low=[0], high=[2.5])
    assert "hash them: tiles:64:63:HASH_SIZE" in one_line_error(parse_features, "tiles:64:63", low=[0] * 4,
                                                                high=[1] * 4)
    assert "more than 100000" in one_line_error(parse_features, "fourier:20", low=[0] * 4, high=[1] * 4)
    f = parse_features("tiles:4:2", **UNIT2)
    assert "observations must have shape [n, 2]" in one_line_error(f.active, np.zeros((3, 3)))
    assert "observation row 1 holds NaN" in one_line_error(f.active, [[0, 0], [np.nan, 0]])


def test_counts_past_int64_are_refused_before_any_cast_wraps():
    # ceil(1000 / 1e-16) = 1e19 cells wrapped to -2^63 in int64, and 2^32 x 2^32 cells to 0: both got past the cap
    assert "aggregate:1e-16 has 1e+19 features, more than 16777216" in one_line_error(
        parse_features, "aggregate:1e-16", **WALK)
    assert "has 1.845e+19 features" in one_line_error(StateAggregation, [0, 0], [1, 1], 2 ** -32)
    assert "has inf features" in one_line_error(parse_features, "aggregate:5e-324", low=[0], high=[1e300])
    assert "onehot has 1e+300 features" in one_line_error(OneHot, [0], [1e300])
    # hashed tiles are numbered t (P + 1)^d + flat in int64 before the hash: 8 (10^6 + 1)^4 is past 2^63
    assert "tiles:8:1000000 over 4 coordinates numbers its tiles up to T (P + 1)^d = 8e+24, past int64" in \
        one_line_error(TileCoding, np.zeros(4), np.ones(4), 8, 1_000_000, 4096)
    assert "past int64" in one_line_error(parse_features, "tiles:8:99999999999999999999:4096", **WALK)
    assert "past int64" in one_line_error(TileCoding, np.zeros(3), np.ones(3), 8, 2 ** 20 - 1, 64)  # 8 2^60 = 2^63
    f = TileCoding(np.zeros(3), np.ones(3), 8, 2 ** 20 - 2, 64)  # the largest below: the twins still agree
    obs = np.random.default_rng(0).uniform(-0.1, 1.1, (500, 3))
    np.testing.assert_array_equal(f.active_compiled(obs), f.active(obs))
    assert f.active(obs).min() >= 0 and f.active(obs).max() < 64


def test_bounds_whose_span_overflows_are_refused():
    # -1e308 .. 1e308 spans inf: tiles gave indices near INT64_MIN, fourier NaN
    for spec in ("tiles:8:4", "fourier:2", "aggregate:1e307", "onehot"):
        assert "bounds of coordinate 0 must be finite with low < high and a finite span high - low" in \
            one_line_error(parse_features, spec, low=[-1e308], high=[1e308])


def test_dense_tables_are_capped_and_sparse_ones_keep_the_features_in_use():
    space = StateSpace.discrete(1000)
    hashed = parse_features("tiles:8:4:1000000", **WALK)  # 40 tiles of the table hashed into 10^6 weights
    message = one_line_error(dense_feature_table, hashed, space)
    assert f"tiles:8:4:1000000 needs a dense table of features [1000, 1000000] (7.45 GiB), more than " \
           f"{MAX_DENSE_ENTRIES:,} numbers (1 GiB)" in message
    x, used = used_feature_table(hashed, space)
    active = feature_table(hashed, space)
    np.testing.assert_array_equal(used, np.unique(active))
    assert x.shape == (1000, len(used)) and len(used) <= 40
    w = np.random.default_rng(1).normal(size=hashed.n_features)
    np.testing.assert_allclose(x @ w[used], w[active].sum(axis=1), rtol=1e-13)
    small = parse_features("tiles:4:2:64", **UNIT2)
    grid = StateSpace.tuple_of([1, 1], ["a", "b"])
    x, used = used_feature_table(small, grid)
    np.testing.assert_array_equal(x, dense_feature_table(small, grid)[:, used])
