"""Compiled twins of Gymnasium's classic-control envs CartPole-v1, MountainCar-v0 and Acrobot-v1, and a compiled
rollout of a linear-softmax policy in them.

Each env's dynamics are a numba function of its float64 state (``*_dynamics``, on scalars; ``*_step`` on a state
array, ``*_advance`` on a row of a 2-d array), written with the floating-point operations of Gymnasium 1.x's single
env (``gymnasium/envs/classic_control/{cartpole,mountain_car,acrobot}.py``) in the same order and the same dtypes,
so a step gives the same next state, observation, reward and ``terminated``, bit for bit:

* CartPole-v1: ``state = (x, x_dot, theta, theta_dot)`` (float64, as Gymnasium keeps ``self.state``), one explicit
  Euler step of ``tau = 0.02`` s of the cart-pole equations (Florian 2005); the observation is the state rounded to
  float32; reward 1.0 on every step, the terminating one included; terminated when ``|x| > 2.4`` or
  ``|theta| > 12 deg``.
* MountainCar-v0: ``state = (position, velocity)``,
  ``v' = clip(v + (a - 1) 0.001 + cos(3 p) (-0.0025), +-0.07)``, ``p' = clip(p + v', -1.2, 0.6)`` (and ``v' = 0`` at
  the left wall); reward -1.0; terminated when ``p' >= 0.5`` and ``v' >= 0``.
* Acrobot-v1 ("book" dynamics): the internal state ``(theta1, theta2, dtheta1, dtheta2)`` is integrated by one RK4
  step of ``dt = 0.2`` s of :func:`acrobot_dsdt` with the torque ``-1, 0, +1``, the angles wrapped into
  ``[-pi, pi]`` and the velocities bounded by ``4 pi`` and ``9 pi``; the observation is
  ``(cos theta1, sin theta1, cos theta2, sin theta2, dtheta1, dtheta2)`` as float32; reward -1.0, or 0.0 on the
  terminating step, when ``-cos(theta1) - cos(theta1 + theta2) > 1``.

Truncation is not the env's: a rollout stops an episode after ``TIME_LIMITS[env_id]`` steps (Gymnasium's TimeLimit).
Resets draw from Gymnasium's distributions (not its draws): CartPole ``U(-0.05, 0.05)`` on 4 components, MountainCar
``p ~ U(-0.6, -0.4)``, ``v = 0``, Acrobot ``U(-0.1, 0.1)`` on 4 components rounded to float32 (Gymnasium keeps its
reset state as float32), from a ``numpy.random.Generator`` passed into the kernel.

What keeps the twins exact, besides the order of the operations: ``x ** 2`` of a float64 (Acrobot's
``dtheta ** 2``, ``d2 ** 2``) is C's ``pow(x, 2.0)`` in NumPy and Python, which is not always ``x * x`` (pow is not
correctly rounded: about 1 square in 1200 differs in the last bit), and numba would fold ``x ** 2.0`` into ``x * x``,
so :func:`libm_pow` calls the C library's ``pow`` under a name LLVM does not know. ``np.cos`` / ``np.sin`` of a
float64 scalar are the C library's (tests/test_classic_control.py checks it where it runs), as numba's ``math.cos`` /
``math.sin`` are; LLVM merges a ``sin`` and a ``cos`` of the same angle into one ``sincos`` call, which gives the same
bits in glibc. numba never fuses a multiply and an add (no ``fastmath``), and ``error_model="numpy"`` makes a
division IEEE's, as NumPy's float64 is (no ZeroDivisionError check, which would also cost speed).

:func:`linear_softmax_rollout` plays episodes of ``pi(a | o) = softmax(W o + b)`` (``o`` the float32 observation as
float64) in blocks of :data:`BLOCK_EPISODES` episodes, each block with its own generator from
``SeedSequence(seed).spawn(n_blocks)``, the blocks on the thread pool, so results depend on the seed and never on
the number of threads; a block plays :data:`LANES` episodes at a time, step by step in turn, so that the processor
overlaps their independent chains of operations. :func:`linear_softmax_rollout_reference` is its plain-Python twin
on Gymnasium's own envs.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
from collections import namedtuple

import numba as nb
import numpy as np
from llvmlite import binding as llvm_binding
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic, overload

from mcrl._core.checks import check_gamma
from mcrl._core.errors import McrlInputError
from mcrl._core.rng import SeedLike, spawn_generators
from mcrl._core.threads import run_blocks
from mcrl.envs._builtins import COMPILED_ENVS

TIME_LIMITS = {"CartPole-v1": 500, "MountainCar-v0": 200, "Acrobot-v1": 500}
"""The ``max_episode_steps`` of each id's TimeLimit in Gymnasium's registry."""

STATE_DIMS = {"CartPole-v1": 4, "MountainCar-v0": 2, "Acrobot-v1": 4}
"""Length of the float64 internal state array of each env."""

OBSERVATION_DIMS = {"CartPole-v1": 4, "MountainCar-v0": 2, "Acrobot-v1": 6}
N_ACTIONS = {"CartPole-v1": 2, "MountainCar-v0": 3, "Acrobot-v1": 3}

BLOCK_EPISODES = 1024
"""Episodes per block of :func:`linear_softmax_rollout`; block ``j`` (episodes ``1024 j ..``) draws from the
``j``-th child of ``SeedSequence(seed)``, so a seed's whole blocks are the same whatever ``n_episodes`` (the last
block, if cut short, plays its last episodes with other draws: its lanes stop taking episodes earlier)."""

LANES = 4
"""Episodes a block plays at a time, interleaved step by step (see :func:`linear_softmax_rollout_kernel`)."""

CartPoleParams = namedtuple("CartPoleParams", ["time_limit"])
MountainCarParams = namedtuple("MountainCarParams", ["time_limit"])
AcrobotParams = namedtuple("AcrobotParams", ["time_limit"])
"""The compiled envs' parameter namedtuples: the kernels are specialised on their types (one kernel per env)."""

PARAMS = {"CartPole-v1": CartPoleParams, "MountainCar-v0": MountainCarParams, "Acrobot-v1": AcrobotParams}
ENV_IDS = {cls: env_id for env_id, cls in PARAMS.items()}


# ---------------------------------------------------------------------------------------------------------------
# pow(x, 2.0) as NumPy and Python compute it
# ---------------------------------------------------------------------------------------------------------------

LIBM_POW_SYMBOL = "mcrl_libm_pow"
"""The name the kernels call the C library's ``pow`` by: LLVM would fold a call to ``pow(x, 2.0)`` into ``x * x``."""


def _register_libm_pow() -> None:
    """Make :data:`LIBM_POW_SYMBOL` resolve to the ``pow`` that NumPy's float64 power and Python's ``float ** int``
    call (the process's C math library), in this process; cached kernels refer to the symbol by name."""
    for library in (None, "libm.so.6", "find m", "ucrtbase", "msvcrt"):
        try:
            if library == "find m":
                library = ctypes.util.find_library("m")
            address = ctypes.cast(ctypes.CDLL(library).pow, ctypes.c_void_p).value
        except (OSError, AttributeError, TypeError):
            continue
        llvm_binding.add_symbol(LIBM_POW_SYMBOL, address)
        return
    raise ImportError("mcrl's classic-control envs need the C math library's pow")


_register_libm_pow()


@intrinsic
def libm_pow(typingctx, x, y):
    """``pow(x, y)`` of the C library (float64), never rewritten by LLVM (see :data:`LIBM_POW_SYMBOL`)."""
    sig = types.float64(types.float64, types.float64)

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.DoubleType(), [ir.DoubleType(), ir.DoubleType()])
        return builder.call(cgutils.get_or_insert_function(builder.module, fnty, LIBM_POW_SYMBOL), args)

    return sig, codegen


@nb.njit(cache=True, nogil=True, error_model="numpy")
def numpy_square(x):
    """``np.float64(x) ** 2`` as NumPy computes it: ``pow(x, 2.0)``, which may differ from ``x * x`` in the last bit."""
    return libm_pow(x, 2.0)


# ---------------------------------------------------------------------------------------------------------------
# CartPole-v1
# ---------------------------------------------------------------------------------------------------------------

CARTPOLE_GRAVITY = 9.8
CARTPOLE_MASSCART = 1.0
CARTPOLE_MASSPOLE = 0.1
CARTPOLE_TOTAL_MASS = CARTPOLE_MASSPOLE + CARTPOLE_MASSCART
CARTPOLE_LENGTH = 0.5  # half the pole's length
CARTPOLE_POLEMASS_LENGTH = CARTPOLE_MASSPOLE * CARTPOLE_LENGTH
CARTPOLE_FORCE_MAG = 10.0
CARTPOLE_TAU = 0.02
CARTPOLE_THETA_THRESHOLD = 12 * 2 * math.pi / 360
CARTPOLE_X_THRESHOLD = 2.4
CARTPOLE_RESET_BOUND = 0.05


@nb.njit(cache=True, nogil=True, error_model="numpy")
def cartpole_dynamics(x, x_dot, theta, theta_dot, action):
    """``(x, x_dot, theta, theta_dot, reward, terminated)`` after ``action`` (1 pushes right, anything else left).

    ``temp = (F + m_p l theta_dot^2 sin theta) / M``,
    ``theta_acc = (g sin theta - cos theta temp) / (l (4/3 - m_p cos^2 theta / M))``,
    ``x_acc = temp - m_p l theta_acc cos theta / M``, then one explicit Euler step of ``tau`` (Gymnasium's
    ``"euler"`` integrator, its old velocities moving the positions). Reward 1.0 (the terminating step included).
    """
    force = CARTPOLE_FORCE_MAG if action == 1 else -CARTPOLE_FORCE_MAG
    costheta = math.cos(theta)
    sintheta = math.sin(theta)
    temp = (force + CARTPOLE_POLEMASS_LENGTH * (theta_dot * theta_dot) * sintheta) / CARTPOLE_TOTAL_MASS
    thetaacc = (CARTPOLE_GRAVITY * sintheta - costheta * temp) / (
        CARTPOLE_LENGTH * (4.0 / 3.0 - CARTPOLE_MASSPOLE * (costheta * costheta) / CARTPOLE_TOTAL_MASS))
    xacc = temp - CARTPOLE_POLEMASS_LENGTH * thetaacc * costheta / CARTPOLE_TOTAL_MASS
    x = x + CARTPOLE_TAU * x_dot
    x_dot = x_dot + CARTPOLE_TAU * xacc
    theta = theta + CARTPOLE_TAU * theta_dot
    theta_dot = theta_dot + CARTPOLE_TAU * thetaacc
    terminated = (x < -CARTPOLE_X_THRESHOLD or x > CARTPOLE_X_THRESHOLD
                  or theta < -CARTPOLE_THETA_THRESHOLD or theta > CARTPOLE_THETA_THRESHOLD)
    return x, x_dot, theta, theta_dot, 1.0, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def cartpole_advance(states, row, action):
    """``(reward, terminated)`` of ``action`` from ``states[row]`` (float64 ``[n, 4]``: ``x, x_dot, theta,
    theta_dot``), which becomes the next state."""
    x, x_dot, theta, theta_dot, reward, terminated = cartpole_dynamics(
        states[row, 0], states[row, 1], states[row, 2], states[row, 3], action)
    states[row, 0] = x
    states[row, 1] = x_dot
    states[row, 2] = theta
    states[row, 3] = theta_dot
    return reward, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def cartpole_step(state, action):
    """``(state, reward, terminated)`` after ``action``; ``state`` (float64 ``[4]``) is updated in place."""
    x, x_dot, theta, theta_dot, reward, terminated = cartpole_dynamics(state[0], state[1], state[2], state[3],
                                                                       action)
    state[0] = x
    state[1] = x_dot
    state[2] = theta
    state[3] = theta_dot
    return state, reward, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def cartpole_observe(states, row, out):
    """Write the observation of ``states[row]`` into ``out[row]`` (float32 or float64 ``[n, 4]``): the state
    rounded to float32 (Gymnasium's ``np.array(self.state, dtype=np.float32)``)."""
    for i in range(4):
        out[row, i] = np.float32(states[row, i])


@nb.njit(cache=True, nogil=True, error_model="numpy")
def cartpole_reset(gen, states, row):
    """Fill ``states[row]`` (float64 ``[n, 4]``) with a start: 4 draws of ``U(-0.05, 0.05)``."""
    for i in range(4):
        states[row, i] = gen.uniform(-CARTPOLE_RESET_BOUND, CARTPOLE_RESET_BOUND)


# ---------------------------------------------------------------------------------------------------------------
# MountainCar-v0
# ---------------------------------------------------------------------------------------------------------------

MOUNTAIN_CAR_MIN_POSITION = -1.2
MOUNTAIN_CAR_MAX_POSITION = 0.6
MOUNTAIN_CAR_MAX_SPEED = 0.07
MOUNTAIN_CAR_GOAL_POSITION = 0.5
MOUNTAIN_CAR_GOAL_VELOCITY = 0.0
MOUNTAIN_CAR_FORCE = 0.001
MOUNTAIN_CAR_GRAVITY = 0.0025
MOUNTAIN_CAR_RESET_LOW, MOUNTAIN_CAR_RESET_HIGH = -0.6, -0.4


@nb.njit(cache=True, nogil=True, error_model="numpy")
def mountain_car_dynamics(position, velocity, action):
    """``(position, velocity, reward, terminated)`` after ``action`` (0 push left, 1 none, 2 push right).

    ``v' = clip(v + ((a - 1) 0.001 + cos(3 p) (-0.0025)), -0.07, 0.07)``, ``p' = clip(p + v', -1.2, 0.6)``,
    ``v' = 0`` if ``p' = -1.2`` and ``v' < 0``. Reward -1.0; terminated when ``p' >= 0.5`` and ``v' >= 0``.
    """
    velocity += (action - 1) * MOUNTAIN_CAR_FORCE + math.cos(3 * position) * (-MOUNTAIN_CAR_GRAVITY)
    velocity = min(max(velocity, -MOUNTAIN_CAR_MAX_SPEED), MOUNTAIN_CAR_MAX_SPEED)
    position += velocity
    position = min(max(position, MOUNTAIN_CAR_MIN_POSITION), MOUNTAIN_CAR_MAX_POSITION)
    if position == MOUNTAIN_CAR_MIN_POSITION and velocity < 0:
        velocity = 0.0
    terminated = position >= MOUNTAIN_CAR_GOAL_POSITION and velocity >= MOUNTAIN_CAR_GOAL_VELOCITY
    return position, velocity, -1.0, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def mountain_car_advance(states, row, action):
    """``(reward, terminated)`` of ``action`` from ``states[row]`` (float64 ``[n, 2]``: position, velocity),
    which becomes the next state."""
    position, velocity, reward, terminated = mountain_car_dynamics(states[row, 0], states[row, 1], action)
    states[row, 0] = position
    states[row, 1] = velocity
    return reward, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def mountain_car_step(state, action):
    """``(state, reward, terminated)`` after ``action``; ``state`` (float64 ``[2]``) is updated in place."""
    position, velocity, reward, terminated = mountain_car_dynamics(state[0], state[1], action)
    state[0] = position
    state[1] = velocity
    return state, reward, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def mountain_car_observe(states, row, out):
    """Write the observation of ``states[row]`` into ``out[row]`` (``[n, 2]``): position and velocity rounded to
    float32."""
    out[row, 0] = np.float32(states[row, 0])
    out[row, 1] = np.float32(states[row, 1])


@nb.njit(cache=True, nogil=True, error_model="numpy")
def mountain_car_reset(gen, states, row):
    """Fill ``states[row]`` (float64 ``[n, 2]``) with a start: position ``U(-0.6, -0.4)`` (one draw), velocity 0."""
    states[row, 0] = gen.uniform(MOUNTAIN_CAR_RESET_LOW, MOUNTAIN_CAR_RESET_HIGH)
    states[row, 1] = 0.0


# ---------------------------------------------------------------------------------------------------------------
# Acrobot-v1
# ---------------------------------------------------------------------------------------------------------------

ACROBOT_DT = 0.2
ACROBOT_LINK_LENGTH_1 = 1.0
ACROBOT_LINK_MASS_1 = 1.0
ACROBOT_LINK_MASS_2 = 1.0
ACROBOT_LINK_COM_POS_1 = 0.5
ACROBOT_LINK_COM_POS_2 = 0.5
ACROBOT_LINK_MOI = 1.0
ACROBOT_GRAVITY = 9.8
ACROBOT_MAX_VEL_1 = 4 * math.pi
ACROBOT_MAX_VEL_2 = 9 * math.pi
ACROBOT_TORQUES = (-1.0, 0.0, 1.0)
ACROBOT_RESET_BOUND = 0.1

# The constant sub-expressions of Gymnasium's _dsdt, evaluated as Python evaluates them there (``lc1**2`` is
# Python's float pow, exact here).
_M1, _M2, _L1 = ACROBOT_LINK_MASS_1, ACROBOT_LINK_MASS_2, ACROBOT_LINK_LENGTH_1
_LC1, _LC2, _I1, _I2 = ACROBOT_LINK_COM_POS_1, ACROBOT_LINK_COM_POS_2, ACROBOT_LINK_MOI, ACROBOT_LINK_MOI
_G = ACROBOT_GRAVITY
_D1_CONSTANT = _M1 * _LC1**2
_D1_SQUARES = _L1**2 + _LC2**2
_D1_COS = 2 * _L1 * _LC2
_D2_SQUARE = _LC2**2
_D2_COS = _L1 * _LC2
_PHI2_COEF = _M2 * _LC2 * _G
_PHI1_SQUARE_COEF = -_M2 * _L1 * _LC2
_PHI1_CROSS_COEF = 2 * _M2 * _L1 * _LC2
_PHI1_GRAVITY_COEF = (_M1 * _LC1 + _M2 * _L1) * _G
_DD2_SQUARE_COEF = _M2 * _L1 * _LC2
_DD2_DENOMINATOR = _M2 * _LC2**2 + _I2
_HALF_PI = math.pi / 2.0
_RK4_DT2 = ACROBOT_DT / 2.0
_RK4_DT6 = ACROBOT_DT / 6.0


@nb.njit(cache=True, nogil=True, error_model="numpy")
def acrobot_dsdt(theta1, theta2, dtheta1, dtheta2, a):
    """``(dtheta1, dtheta2, ddtheta1, ddtheta2)``: the time derivative of the state under torque ``a`` (the "book"
    dynamics of Sutton & Barto, Gymnasium's default).

    ``d1 = m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos theta2) + I1 + I2``, ``d2 = m2 (lc2^2 + l1 lc2 cos theta2) + I2``,
    ``phi2 = m2 lc2 g cos(theta1 + theta2 - pi/2)``,
    ``phi1 = -m2 l1 lc2 dtheta2^2 sin theta2 - 2 m2 l1 lc2 dtheta2 dtheta1 sin theta2 + (m1 lc1 + m2 l1) g
    cos(theta1 - pi/2) + phi2``,
    ``ddtheta2 = (a + d2/d1 phi1 - m2 l1 lc2 dtheta1^2 sin theta2 - phi2) / (m2 lc2^2 + I2 - d2^2 / d1)``,
    ``ddtheta1 = -(d2 ddtheta2 + phi1) / d1``.
    """
    cos2 = math.cos(theta2)
    sin2 = math.sin(theta2)
    d1 = _D1_CONSTANT + _M2 * (_D1_SQUARES + _D1_COS * cos2) + _I1 + _I2
    d2 = _M2 * (_D2_SQUARE + _D2_COS * cos2) + _I2
    phi2 = _PHI2_COEF * math.cos(theta1 + theta2 - _HALF_PI)
    phi1 = (_PHI1_SQUARE_COEF * numpy_square(dtheta2) * sin2
            - _PHI1_CROSS_COEF * dtheta2 * dtheta1 * sin2
            + _PHI1_GRAVITY_COEF * math.cos(theta1 - _HALF_PI)
            + phi2)
    ddtheta2 = (a + d2 / d1 * phi1 - _DD2_SQUARE_COEF * numpy_square(dtheta1) * sin2 - phi2) / (
        _DD2_DENOMINATOR - numpy_square(d2) / d1)
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return dtheta1, dtheta2, ddtheta1, ddtheta2


@nb.njit(cache=True, nogil=True, error_model="numpy")
def wrap(x, m, big_m):
    """``x`` wrapped into ``[m, M]`` by whole turns ``M - m`` (Gymnasium's ``acrobot.wrap``)."""
    diff = big_m - m
    while x > big_m:
        x = x - diff
    while x < m:
        x = x + diff
    return x


@nb.njit(cache=True, nogil=True, error_model="numpy")
def bound(x, m, big_m):
    """``min(max(x, m), M)`` (Gymnasium's ``acrobot.bound``)."""
    return min(max(x, m), big_m)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def acrobot_dynamics(theta1, theta2, dtheta1, dtheta2, action):
    """``(theta1, theta2, dtheta1, dtheta2, reward, terminated)`` after ``action`` (torque -1, 0, +1).

    One RK4 step of ``dt = 0.2`` (Gymnasium's ``rk4`` over ``[0, dt]``):
    ``k1 = f(y)``, ``k2 = f(y + dt/2 k1)``, ``k3 = f(y + dt/2 k2)``, ``k4 = f(y + dt k3)``,
    ``y' = y + dt/6 (k1 + 2 k2 + 2 k3 + k4)``, then the angles wrapped into ``[-pi, pi]`` and the velocities bounded
    by ``4 pi`` and ``9 pi``. Reward -1.0, or 0.0 when terminated (``-cos theta1 - cos(theta1 + theta2) > 1``).
    The torque is the augmented state's 5th component, whose derivative is 0, so it is the same in every stage.
    """
    a = ACROBOT_TORQUES[action]
    y0, y1, y2, y3 = theta1, theta2, dtheta1, dtheta2
    k1_0, k1_1, k1_2, k1_3 = acrobot_dsdt(y0, y1, y2, y3, a)
    k2_0, k2_1, k2_2, k2_3 = acrobot_dsdt(y0 + _RK4_DT2 * k1_0, y1 + _RK4_DT2 * k1_1, y2 + _RK4_DT2 * k1_2,
                                          y3 + _RK4_DT2 * k1_3, a)
    k3_0, k3_1, k3_2, k3_3 = acrobot_dsdt(y0 + _RK4_DT2 * k2_0, y1 + _RK4_DT2 * k2_1, y2 + _RK4_DT2 * k2_2,
                                          y3 + _RK4_DT2 * k2_3, a)
    k4_0, k4_1, k4_2, k4_3 = acrobot_dsdt(y0 + ACROBOT_DT * k3_0, y1 + ACROBOT_DT * k3_1, y2 + ACROBOT_DT * k3_2,
                                          y3 + ACROBOT_DT * k3_3, a)
    n0 = wrap(y0 + _RK4_DT6 * (k1_0 + 2 * k2_0 + 2 * k3_0 + k4_0), -math.pi, math.pi)
    n1 = wrap(y1 + _RK4_DT6 * (k1_1 + 2 * k2_1 + 2 * k3_1 + k4_1), -math.pi, math.pi)
    n2 = bound(y2 + _RK4_DT6 * (k1_2 + 2 * k2_2 + 2 * k3_2 + k4_2), -ACROBOT_MAX_VEL_1, ACROBOT_MAX_VEL_1)
    n3 = bound(y3 + _RK4_DT6 * (k1_3 + 2 * k2_3 + 2 * k3_3 + k4_3), -ACROBOT_MAX_VEL_2, ACROBOT_MAX_VEL_2)
    terminated = -math.cos(n0) - math.cos(n1 + n0) > 1.0
    return n0, n1, n2, n3, 0.0 if terminated else -1.0, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def acrobot_advance(states, row, action):
    """``(reward, terminated)`` of ``action`` from ``states[row]`` (float64 ``[n, 4]``: theta1, theta2, dtheta1,
    dtheta2), which becomes the next state."""
    n0, n1, n2, n3, reward, terminated = acrobot_dynamics(states[row, 0], states[row, 1], states[row, 2],
                                                          states[row, 3], action)
    states[row, 0] = n0
    states[row, 1] = n1
    states[row, 2] = n2
    states[row, 3] = n3
    return reward, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def acrobot_step(state, action):
    """``(state, reward, terminated)`` after ``action``; ``state`` (float64 ``[4]``) is updated in place."""
    n0, n1, n2, n3, reward, terminated = acrobot_dynamics(state[0], state[1], state[2], state[3], action)
    state[0] = n0
    state[1] = n1
    state[2] = n2
    state[3] = n3
    return state, reward, terminated


@nb.njit(cache=True, nogil=True, error_model="numpy")
def acrobot_observe(states, row, out):
    """Write the observation of ``states[row]`` into ``out[row]`` (``[n, 6]``): ``cos theta1, sin theta1,
    cos theta2, sin theta2, dtheta1, dtheta2``, each rounded to float32 (Gymnasium's ``_get_ob``)."""
    out[row, 0] = np.float32(math.cos(states[row, 0]))
    out[row, 1] = np.float32(math.sin(states[row, 0]))
    out[row, 2] = np.float32(math.cos(states[row, 1]))
    out[row, 3] = np.float32(math.sin(states[row, 1]))
    out[row, 4] = np.float32(states[row, 2])
    out[row, 5] = np.float32(states[row, 3])


@nb.njit(cache=True, nogil=True, error_model="numpy")
def acrobot_reset(gen, states, row):
    """Fill ``states[row]`` (float64 ``[n, 4]``) with a start: 4 draws of ``U(-0.1, 0.1)``, each rounded to float32
    as Gymnasium's reset state is."""
    for i in range(4):
        states[row, i] = np.float32(gen.uniform(-ACROBOT_RESET_BOUND, ACROBOT_RESET_BOUND))


# ---------------------------------------------------------------------------------------------------------------
# One kernel for the three envs
# ---------------------------------------------------------------------------------------------------------------

def classic_reset(params, gen, states, row):  # pragma: no cover - numba overloads replace it
    """Fill ``states[row]`` with a start of the env of ``params``, drawn from ``gen``."""
    raise NotImplementedError("classic_reset is only callable from numba kernels")


def classic_step(params, states, row, action):  # pragma: no cover
    """``(reward, terminated)`` of ``action`` from ``states[row]``, which becomes the next state."""
    raise NotImplementedError("classic_step is only callable from numba kernels")


def classic_observe(params, states, row, out):  # pragma: no cover
    """Write the observation of ``states[row]`` into ``out[row]``."""
    raise NotImplementedError("classic_observe is only callable from numba kernels")


_RULES = {CartPoleParams: (cartpole_reset, cartpole_advance, cartpole_observe),
          MountainCarParams: (mountain_car_reset, mountain_car_advance, mountain_car_observe),
          AcrobotParams: (acrobot_reset, acrobot_advance, acrobot_observe)}
"""Each env's ``(reset, advance, observe)``. They work on a row of 2-d arrays, not on a row's view: a view held
across a step costs two atomic reference-count updates per step."""


def _params_class(params_type):
    if isinstance(params_type, types.BaseNamedTuple) and params_type.instance_class in _RULES:
        return params_type.instance_class
    return None


@overload(classic_reset)
def _classic_reset(params, gen, states, row):
    cls = _params_class(params)
    if cls is not None:
        reset = _RULES[cls][0]

        def impl(params, gen, states, row):
            reset(gen, states, row)
        return impl


@overload(classic_step)
def _classic_step(params, states, row, action):
    cls = _params_class(params)
    if cls is not None:
        advance = _RULES[cls][1]

        def impl(params, states, row, action):
            return advance(states, row, action)
        return impl


@overload(classic_observe)
def _classic_observe(params, states, row, out):
    cls = _params_class(params)
    if cls is not None:
        observe = _RULES[cls][2]

        def impl(params, states, row, out):
            observe(states, row, out)
        return impl


def linear_softmax_action(params, weights, bias, obs, scratch, row, u):  # pragma: no cover - numba overload
    """An action of ``softmax(weights @ obs[row] + bias)`` drawn by inverse CDF from the uniform ``u``, in a kernel.

    ``z_a = (sum_j w_aj o_j) + b_a`` (the sum in the order of ``j``), ``e_a = exp(z_a - max_b z_b)`` (exactly 1.0
    for the first largest logit, without calling ``exp``), ``c_a = e_0 + ... + e_a``: the action is the number of
    ``a < k - 1`` with ``c_a <= u c_{k-1}`` (the first ``a`` with ``u c_{k-1} < c_a``, else ``k - 1``), counted
    without branches, as the draw is random. ``weights`` float64 ``[k, d]``, ``bias`` ``[k]``, ``obs``
    ``[n, d]``; ``scratch[row]`` (float64 ``[n, k]``) is overwritten. ``k`` and ``d`` are the env's (from
    ``params``), so numba unrolls the loops.
    """
    raise NotImplementedError("linear_softmax_action is only callable from numba kernels")


@overload(linear_softmax_action)
def _linear_softmax_action(params, weights, bias, obs, scratch, row, u):
    cls = _params_class(params)
    if cls is None:
        return None
    env_id = ENV_IDS[cls]
    k, d = N_ACTIONS[env_id], OBSERVATION_DIMS[env_id]

    if k == 2:  # CartPole: the same numbers without the scratch row (a little faster)
        def impl_two(params, weights, bias, obs, scratch, row, u):
            z0 = 0.0
            for j in range(d):
                z0 += weights[0, j] * obs[row, j]
            z0 += bias[0]
            z1 = 0.0
            for j in range(d):
                z1 += weights[1, j] * obs[row, j]
            z1 += bias[1]
            first = z0 >= z1  # the first largest logit has e = 1.0
            e = math.exp((z1 if first else z0) - (z0 if first else z1))
            e0 = 1.0 if first else e
            e1 = e if first else 1.0
            return int(u * (e0 + e1) >= e0)
        return impl_two

    def impl(params, weights, bias, obs, scratch, row, u):
        top = -np.inf
        best = 0
        for a in range(k):
            s = 0.0
            for j in range(d):
                s += weights[a, j] * obs[row, j]
            s += bias[a]
            scratch[row, a] = s
            if s > top:
                top = s
                best = a
        # exp of the k - 1 other logits only (indices best + 1, ..., best + k - 1 mod k): no branch on the data
        for r in range(1, k):
            a = (best + r) % k
            scratch[row, a] = math.exp(scratch[row, a] - top)
        scratch[row, best] = 1.0
        total = 0.0
        for a in range(k):
            total += scratch[row, a]
        threshold = u * total
        cumulative = 0.0
        action = 0
        for a in range(k - 1):
            cumulative += scratch[row, a]
            action += threshold >= cumulative
        return action
    return impl


@nb.njit(cache=True, nogil=True, error_model="numpy")
def linear_softmax_rollout_kernel(params, weights, bias, gamma, gen, states, obs, scratch, returns, lengths,
                                  truncated):
    """Play ``len(returns)`` episodes of the linear-softmax policy on the env of ``params``, ``L = len(states)``
    episodes at a time (lanes), from resets.

    Lane ``l`` holds the state of one episode in ``states[l]`` (work arrays: ``states`` float64 ``[L, state dim]``,
    ``obs`` ``[L, observation dim]``, ``scratch`` ``[L, k]``). Episodes ``0 .. L - 1`` start in lanes ``0 .. L - 1``
    (their resets drawn from ``gen`` in that order); then, round after round, each busy lane in turn draws the
    uniform of its action (``gen.random()``) and steps, and a lane whose episode has ended (terminated, or
    ``params.time_limit`` steps) writes it and starts the next episode at once (its reset's draws). The steps of
    different lanes are independent, so the processor overlaps them: one episode's steps form one chain of
    dependent operations (three divisions and an ``exp`` long in CartPole) that would leave it waiting.

    Writes, for episode ``i``: the discounted return ``sum_t gamma^t R_{t+1}``, the number of steps and whether the
    time limit (not termination) ended it.
    """
    n = len(returns)
    n_lanes = states.shape[0]
    time_limit = params.time_limit
    episode = np.full(n_lanes, -1, np.int64)
    g = np.zeros(n_lanes)
    discount = np.ones(n_lanes)
    t = np.zeros(n_lanes, np.int64)
    started = 0
    for lane in range(min(n_lanes, n)):
        classic_reset(params, gen, states, lane)
        episode[lane] = started
        started += 1
    busy = started
    while busy > 0:
        for lane in range(n_lanes):
            i = episode[lane]
            if i < 0:
                continue
            classic_observe(params, states, lane, obs)
            a = linear_softmax_action(params, weights, bias, obs, scratch, lane, gen.random())
            reward, terminated = classic_step(params, states, lane, a)
            g[lane] += discount[lane] * reward
            discount[lane] *= gamma
            t[lane] += 1
            if terminated or t[lane] == time_limit:
                returns[i] = g[lane]
                lengths[i] = t[lane]
                truncated[i] = not terminated
                g[lane] = 0.0
                discount[lane] = 1.0
                t[lane] = 0
                if started < n:
                    classic_reset(params, gen, states, lane)
                    episode[lane] = started
                    started += 1
                else:
                    episode[lane] = -1
                    busy -= 1


@nb.njit(cache=True, nogil=True, error_model="numpy")
def reset_states_kernel(params, gen, states):
    """Fill each row of ``states`` (float64 ``[n, state dim]``) with a reset of the env of ``params``."""
    for row in range(states.shape[0]):
        classic_reset(params, gen, states, row)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def observe_kernel(params, states, out):
    """Write the observation of each row of ``states`` into the same row of ``out``."""
    for row in range(states.shape[0]):
        classic_observe(params, states, row, out)


# ---------------------------------------------------------------------------------------------------------------
# Python entry points
# ---------------------------------------------------------------------------------------------------------------

_STEPS = {"CartPole-v1": cartpole_step, "MountainCar-v0": mountain_car_step, "Acrobot-v1": acrobot_step}


def check_env_id(env_id: str) -> str:
    """``env_id`` if it has a compiled twin here, else McrlInputError."""
    if env_id not in COMPILED_ENVS:
        raise McrlInputError(f"no compiled classic-control env {env_id!r}; there are {', '.join(COMPILED_ENVS)}")
    return env_id


def env_params(env_id: str):
    """The parameter namedtuple of ``env_id`` (its TimeLimit)."""
    return PARAMS[check_env_id(env_id)](TIME_LIMITS[env_id])


def step(env_id: str, state: np.ndarray, action: int) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """``(next state, observation, reward, terminated)`` of one step from ``state`` (not changed), in Python."""
    next_state = np.array(state, dtype=np.float64)
    _, reward, terminated = _STEPS[check_env_id(env_id)](next_state, int(action))
    return next_state, observation(env_id, next_state), float(reward), bool(terminated)


def observation(env_id: str, states: np.ndarray) -> np.ndarray:
    """The float32 observation of the internal state ``states`` of ``env_id`` (``[state dim]``, or one per row of
    ``[n, state dim]``)."""
    states = np.asarray(states, dtype=np.float64)
    rows = np.ascontiguousarray(states.reshape(-1, STATE_DIMS[check_env_id(env_id)]))
    out = np.empty((len(rows), OBSERVATION_DIMS[env_id]), np.float32)
    observe_kernel(env_params(env_id), rows, out)
    return out.reshape(*states.shape[:-1], OBSERVATION_DIMS[env_id])


def reset_states(env_id: str, n: int, gen: np.random.Generator) -> np.ndarray:
    """float64 ``[n, state dim]``: ``n`` compiled resets of ``env_id`` drawn from ``gen``."""
    states = np.empty((int(n), STATE_DIMS[check_env_id(env_id)]))
    reset_states_kernel(env_params(env_id), gen, states)
    return states


def check_linear_policy(env_id: str, weights, bias) -> tuple[np.ndarray, np.ndarray]:
    """``(weights, bias)`` as C-contiguous float64 ``[k, d]`` and ``[k]`` that fit ``env_id`` (``k`` its actions,
    ``d`` its observation's length), finite; McrlInputError otherwise. Always copies (writeable arrays: a read-only
    one would be another type for numba, compiled again)."""
    try:
        w = np.array(weights, dtype=np.float64, order="C")
        b = np.array(bias, dtype=np.float64, order="C")
    except (TypeError, ValueError) as error:
        raise McrlInputError(f"linear-softmax weights and bias must be arrays of numbers ({error})") from None
    k, d = N_ACTIONS[env_id], OBSERVATION_DIMS[env_id]
    if w.shape != (k, d):
        raise McrlInputError(f"{env_id} takes linear-softmax weights of shape [{k}, {d}] ({k} actions, observations "
                             f"of length {d}), got shape {list(w.shape)}")
    if b.shape != (k,):
        raise McrlInputError(f"{env_id} takes a linear-softmax bias of length {k}, got shape {list(b.shape)}")
    if not (np.isfinite(w).all() and np.isfinite(b).all()):
        raise McrlInputError("linear-softmax weights and bias must be finite numbers")
    return w, b


def _check_episodes(n_episodes) -> int:
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int | np.integer) or n_episodes < 0:
        raise McrlInputError(f"n_episodes must be a non-negative integer, got {n_episodes!r}")
    return int(n_episodes)


def block_bounds(n_episodes: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of each block of :data:`BLOCK_EPISODES` episodes."""
    return [(start, min(start + BLOCK_EPISODES, n_episodes)) for start in range(0, n_episodes, BLOCK_EPISODES)]


def linear_softmax_rollout(env_id: str, weights, bias, n_episodes: int, *, seed: SeedLike = 0, gamma: float = 1.0,
                           threads: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(returns float64 [n], lengths int64 [n], truncated bool [n])`` of ``n_episodes`` episodes of
    ``pi(a | o) = softmax(weights @ o + bias)`` in the compiled twin of ``env_id``.

    ``weights`` float64 ``[k, d]`` and ``bias`` ``[k]`` (``k`` actions, ``d`` the observation's length: CartPole 2 x 4,
    MountainCar 3 x 2, Acrobot 3 x 6); ``o`` is the float32 observation as float64. Each episode starts from a reset
    and runs until terminated or the env's TimeLimit (:data:`TIME_LIMITS`); ``returns`` are
    ``sum_t gamma^t R_{t+1}``, ``truncated`` is True when the time limit ended an episode that had not terminated
    (Gymnasium's TimeLimit also says truncated when the last allowed step terminates; here that is a termination).
    Episodes run in blocks of :data:`BLOCK_EPISODES`, block ``j`` drawing from the ``j``-th generator of
    ``SeedSequence(seed).spawn(n_blocks)``, on ``threads`` threads (default ``MCRL_THREADS`` or the cores): the
    results depend on the seed, never on the number of threads.
    """
    params = env_params(env_id)
    w, b = check_linear_policy(env_id, weights, bias)
    n = _check_episodes(n_episodes)
    gamma = check_gamma(gamma)
    returns = np.zeros(n)
    lengths = np.zeros(n, np.int64)
    truncated = np.zeros(n, np.bool_)
    bounds = block_bounds(n)
    generators = spawn_generators(seed, len(bounds))
    state_dim, obs_dim = STATE_DIMS[env_id], OBSERVATION_DIMS[env_id]

    def run(block: int) -> None:
        start, stop = bounds[block]
        linear_softmax_rollout_kernel(params, w, b, gamma, generators[block], np.empty((LANES, state_dim)),
                                      np.empty((LANES, obs_dim)), np.empty((LANES, len(b))), returns[start:stop],
                                      lengths[start:stop], truncated[start:stop])

    if bounds:
        run_blocks(run, list(range(len(bounds))), threads)
    return returns, lengths, truncated


# ---------------------------------------------------------------------------------------------------------------
# The plain-Python twin, on Gymnasium's envs
# ---------------------------------------------------------------------------------------------------------------

def linear_softmax_action_reference(weights: np.ndarray, bias: np.ndarray, obs: list[float], u: float) -> int:
    """Plain-Python twin of :func:`linear_softmax_action` (``math.exp``, the same sums in the same order)."""
    k, d = weights.shape
    logits = []
    for a in range(k):
        s = 0.0
        for j in range(d):
            s += float(weights[a, j]) * obs[j]
        logits.append(s + float(bias[a]))
    top = max(logits)
    exps = [1.0 if z == top else math.exp(z - top) for z in logits]
    total = 0.0
    for e in exps:
        total += e
    threshold = u * total
    cumulative = 0.0
    for a in range(k - 1):
        cumulative += exps[a]
        if threshold < cumulative:
            return a
    return k - 1


def _reset_reference(env_id: str, env, gen: np.random.Generator) -> np.ndarray:
    """Reset Gymnasium's unwrapped ``env`` and replace its start by one drawn from ``gen`` as the kernels draw it,
    kept as Gymnasium keeps it; returns the float32 observation."""
    env.reset()
    if env_id == "CartPole-v1":
        env.state = gen.uniform(-CARTPOLE_RESET_BOUND, CARTPOLE_RESET_BOUND, size=4)
        return np.array(env.state, dtype=np.float32)
    if env_id == "MountainCar-v0":
        env.state = np.array([gen.uniform(MOUNTAIN_CAR_RESET_LOW, MOUNTAIN_CAR_RESET_HIGH), 0])
        return np.array(env.state, dtype=np.float32)
    env.state = gen.uniform(-ACROBOT_RESET_BOUND, ACROBOT_RESET_BOUND, size=4).astype(np.float32)
    return env._get_ob()


def _start_reference_episode(env_id: str, env, pending, gen: np.random.Generator) -> dict | None:
    """The next episode of ``pending`` started in Gymnasium's ``env``, or None when the block has no more."""
    i = next(pending, None)
    if i is None:
        return None
    return {"i": i, "obs": _reset_reference(env_id, env, gen), "g": 0.0, "discount": 1.0, "t": 0}


def linear_softmax_rollout_reference(env_id: str, weights, bias, n_episodes: int, *, seed: SeedLike = 0,
                                     gamma: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain-Python twin of :func:`linear_softmax_rollout` (used by the tests, on a few episodes): the same blocks,
    generators, lanes and order of draws, the policy in Python floats, and the steps taken by
    ``gymnasium.make(env_id).unwrapped`` itself (one env per lane)."""
    import gymnasium

    check_env_id(env_id)
    w, b = check_linear_policy(env_id, weights, bias)
    n = _check_episodes(n_episodes)
    gamma = check_gamma(gamma)
    envs = [gymnasium.make(env_id).unwrapped for _ in range(LANES)]
    limit = TIME_LIMITS[env_id]
    returns, lengths, truncated = np.zeros(n), np.zeros(n, np.int64), np.zeros(n, np.bool_)
    bounds = block_bounds(n)
    for (start, stop), gen in zip(bounds, spawn_generators(seed, len(bounds)), strict=True):
        pending = iter(range(start, stop))
        lanes = [_start_reference_episode(env_id, env, pending, gen) for env in envs]
        while any(lanes):
            for lane, run in enumerate(lanes):
                if run is None:
                    continue
                a = linear_softmax_action_reference(w, b, [float(o) for o in run["obs"]], float(gen.random()))
                run["obs"], reward, terminated, _, _ = envs[lane].step(a)
                run["g"] += run["discount"] * float(reward)
                run["discount"] *= gamma
                run["t"] += 1
                if terminated or run["t"] == limit:
                    i = run["i"]
                    returns[i], lengths[i], truncated[i] = run["g"], run["t"], not terminated
                    lanes[lane] = _start_reference_episode(env_id, envs[lane], pending, gen)
    for env in envs:
        env.close()
    return returns, lengths, truncated
