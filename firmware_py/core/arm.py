"""The arm model interface for N joints: M(q), the bias C(q, q') q' + G(q), gravity, forward dynamics.

Why a narrow interface: the paper's method is decentralized (one observer and one BSM law per joint), and the
joints are coupled only through the nominal model, so the N-joint law (firmware_py.core.controller_n) and the
N-joint plant (plant_emulator.plant_n) need nothing of an arm but these few functions. Implementations are
registered by name, like python-can's bus backends:

- ``two-link``: the built-in planar arm of the paper (firmware_py.core.dynamics.ArmDynamics, the compiled
  hot path), wrapped without changing one operation, so the N-joint path on it is bit-identical to the
  two-link path;
- ``urdf``: any serial chain from a URDF through Pinocchio (hil_contracts.urdf_model, registered when that
  module is imported; the pure core never imports Pinocchio).

Vectors are plain lists of floats (length n); matrices are lists of rows.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from firmware_py.core.dynamics import ArmDynamics
from firmware_py.core.model import ArmModel

Vec = list[float]


class ArmDynamicsN:
    """What the N-joint law and plant ask of an arm. `joint_names` are the actuated joints in chain order."""

    n: int = 0
    joint_names: tuple[str, ...] = ()

    def mass_matrix(self, q: Sequence[float]) -> list[Vec]:
        raise NotImplementedError

    def inverse_mass(self, q: Sequence[float]) -> list[Vec]:
        """M(q)^-1 (the paper's G(q))."""
        raise NotImplementedError

    def gravity(self, q: Sequence[float]) -> Vec:
        raise NotImplementedError

    def coriolis(self, q: Sequence[float], dq: Sequence[float]) -> Vec:
        """C(q, q') q' (Coriolis and centrifugal torques)."""
        raise NotImplementedError

    def bias(self, q: Sequence[float], dq: Sequence[float]) -> Vec:
        """C(q, q') q' + G(q)."""
        raise NotImplementedError

    def accel(self, q: Sequence[float], dq: Sequence[float], r: Sequence[float]) -> Vec:
        """q'' = M(q)^-1 (r - C(q, q') q' - G(q)) for a net generalized force r."""
        raise NotImplementedError


class TwoLinkN(ArmDynamicsN):
    """The paper's two-link arm behind the N-joint interface: every call is one call of ArmDynamics, so the
    floats are exactly those of the two-link path."""

    joint_names = ("alpha", "beta")

    def __init__(self, model: ArmModel) -> None:
        self.n = 2
        self.dyn = ArmDynamics(model)

    def mass_matrix(self, q: Sequence[float]) -> list[Vec]:
        m11, m12, m22 = self.dyn.mass_matrix(q[1])
        return [[m11, m12], [m12, m22]]

    def inverse_mass(self, q: Sequence[float]) -> list[Vec]:
        g11, g12, g22 = self.dyn.inverse_mass(q[1])
        return [[g11, g12], [g12, g22]]

    def gravity(self, q: Sequence[float]) -> Vec:
        return list(self.dyn.gravity(q[0], q[1]))

    def coriolis(self, q: Sequence[float], dq: Sequence[float]) -> Vec:
        c11, c12, c21, c22 = self.dyn.coriolis_matrix(q[1], dq[0], dq[1])
        return [c11 * dq[0] + c12 * dq[1], c21 * dq[0] + c22 * dq[1]]

    def bias(self, q: Sequence[float], dq: Sequence[float]) -> Vec:
        return list(self.dyn.bias(q[0], q[1], dq[0], dq[1]))

    def accel(self, q: Sequence[float], dq: Sequence[float], r: Sequence[float]) -> Vec:
        return list(self.dyn.accel(q[0], q[1], dq[0], dq[1], r[0], r[1]))


# name -> factory(spec) -> ArmDynamicsN; `spec` is whatever the implementation's scenario section parses to
MODELS: dict[str, Callable[[Any], ArmDynamicsN]] = {}


def register_model(name: str, factory: Callable[[Any], ArmDynamicsN]) -> None:
    """Make an implementation available by name (a later registration of the same name replaces it)."""
    MODELS[name] = factory


def make_model(name: str, spec: Any) -> ArmDynamicsN:
    if name not in MODELS:
        raise ValueError(f"unknown arm model {name!r} (registered: {', '.join(sorted(MODELS))})")
    return MODELS[name](spec)


register_model("two-link", TwoLinkN)
