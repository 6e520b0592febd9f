"""Random numbers drawn inside the simulated cell's compiled period (splitmix64, Box-Muller): for the
world's effects whose draws are not handed in by the cell's generators (``sim.cell.Draws``), so that
switching such an effect on leaves every other draw of a seed as it was. A generator is one uint64
of state in a record; the same seed gives the same sequence."""

from __future__ import annotations

import math

import numpy as np

from ronaf.models.jit import njit, warms_up

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)


@njit(cache=True)
def next_u64(state: np.ndarray) -> np.uint64:
    """The next 64 random bits of the generator whose state is ``state[0]`` (uint64 array)."""
    z = state[0] + _GOLDEN
    state[0] = z
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True)
def uniform(state: np.ndarray) -> float:
    """A uniform draw on (0, 1)."""
    return ((next_u64(state) >> _S11) + 0.5) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def normal(state: np.ndarray) -> float:
    """A standard normal draw (Box-Muller, one of the pair)."""
    return math.sqrt(-2.0 * math.log(uniform(state))) * math.cos(2.0 * math.pi * uniform(state))


def seed_state(seed: int) -> np.ndarray:
    """A generator's state (uint64 array of one) from an integer seed."""
    return np.array([np.uint64(seed % 2**64)], dtype=np.uint64)


@warms_up
def _warm_up() -> None:
    normal(seed_state(1))
