"""Cavitation models of the land films, behind one contract and one registry (docs/model.md 3.5).

A model tells the film operator (hifi_solver.film.reynolds) what the fill rho / rho0 is, how the
viscosity scales with it, whether the fill is an unknown of its own with a complementarity
equation, how to reach a hard problem by continuation, and which code the compiled coupled
system (hifi_solver._kernels) knows it by. :data:`CAVITATION_MODELS` maps each name to its class
and is the one list of names: the case's ``interface.cavitation`` choices, ``solve_stationary``'s
``cavitation`` argument and the cycle solver all read it. :func:`cavitation_model` builds a model
from the case's fields (or solve_stationary's arguments) and the film's pressure scale; no caller
asks which model it holds.

- ``haggstrom``: the paper's density/viscosity scaling, one unknown (p) per node;
- ``lcp``: mass-conserving complementarity (Giacopini et al. 2010, Almqvist et al. 2014):
  unknowns p and theta, p >= 0, 1 - theta >= 0, p (1 - theta) = 0, as the Fischer-Burmeister
  equation phi(p / p_scale, 1 - theta) = 0 solved by semismooth Newton;
- ``half_sommerfeld``: the full-film (linear) equation, negative pressures dropped from loads.

The compiled cycle solver takes the viscosity factor equal to the fill, which holds for all three
(Häggström scales both alike; LCP's eta / eta0 is theta; half-Sommerfeld's are 1); the contract's
``viscosity_factor`` states it and the contract tests check its derivative.

A new model is its class here, registered with :func:`register`, and its parameters as fields of
the case's ``interface`` section; to run in the compiled cycle solver it also needs a branch in
the kernels' ``pressure_fill`` (its ``kernel_code``, a constant of hifi_solver._model_codes).
numpy is imported inside the methods: the case imports this module, and `tlocr case validate`
stays fast without numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from hifi_solver import _model_codes

if TYPE_CHECKING:
    from numpy.typing import NDArray

__all__ = [
    "CAVITATION_MODELS",
    "Cavitation",
    "ComplementarityCavitation",
    "Haggstrom",
    "HalfSommerfeld",
    "LinearComplementarity",
    "cavitation_model",
    "register",
]


class Cavitation(Protocol):
    """What a cavitation model tells the film operator and the cycle solver."""

    name: ClassVar[str]
    complementarity: ClassVar[bool]  # True: fill is a second unknown with a complementarity equation
    # The model in the compiled coupled system (hifi_solver._kernels.pressure_fill); None: the
    # cycle solver cannot run it (the stationary and transient film solvers can).
    kernel_code: ClassVar[int | None]
    # Newton starts from the full-film pressure (True) or from the ambient ramp (False).
    starts_full_film: ClassVar[bool]

    @classmethod
    def from_parameters(cls, parameters: Any, pressure_scale: float) -> Cavitation:
        """The model with its parameters read as attributes of ``parameters`` (the case's
        ``interface`` section, or solve_stationary's arguments) for a film whose pressures are
        of the order of ``pressure_scale`` [Pa]."""
        ...

    def fill(self, pressure: NDArray) -> tuple[NDArray, NDArray]:
        """rho / rho0 and its derivative d/dp [1/Pa] (models whose fill follows the pressure)."""
        ...

    def viscosity_factor(self, pressure: NDArray, fill: NDArray) -> tuple[NDArray, NDArray]:
        """eta / eta0 at the nodes (for the friction of docs/model.md 3.7) and its derivative d/dp
        [1/Pa] at fixed fill (a complementarity model's fill is an unknown of its own)."""
        ...

    def continuation(self, pressure_scale: float) -> tuple[Cavitation, ...]:
        """Easier models that lead to this one, each solve starting from the one before, for a
        film whose Newton fails from the start; empty when there is none."""
        ...


class ComplementarityCavitation(Cavitation, Protocol):
    """A model whose fill is an unknown of its own (``complementarity`` True): its complementarity
    rows over the interior nodes."""

    def fischer_burmeister(self, pressure: NDArray, fill: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """The rows phi (n,) and their derivatives d phi/dp [1/Pa] and d phi/dfill."""
        ...

    def complementarity_magnitude(self, pressure: NDArray, fill: NDArray) -> NDArray:
        """The size of the terms that cancel in each row (n,), which bounds its round-off."""
        ...


CAVITATION_MODELS: dict[str, type[Cavitation]] = {}


def register(model: type[Cavitation]) -> type[Cavitation]:
    """Add a model class to CAVITATION_MODELS under its ``name`` (a class decorator)."""
    if model.name in CAVITATION_MODELS:
        raise ValueError(f"cavitation model {model.name!r} is registered already")
    CAVITATION_MODELS[model.name] = model
    return model


def cavitation_model(name: str, parameters: Any = None, *, pressure_scale: float = 1e6) -> Cavitation:
    """The registered model ``name`` with its parameters from ``parameters`` (None: the case's
    defaults) for pressures of the order of ``pressure_scale`` [Pa]."""
    try:
        model = CAVITATION_MODELS[name]
    except KeyError:
        raise ValueError(
            f"cavitation = {name!r} is not allowed: expected one of {', '.join(CAVITATION_MODELS)}"
        ) from None
    if parameters is None:  # Häggström's defaults are the case's (hifi_solver.case.Interface reads them)
        parameters = Haggstrom()
    return model.from_parameters(parameters, pressure_scale)


def _compiled(kernel: Callable[..., tuple[NDArray, ...]], *arrays: NDArray, parameters: tuple = ()
              ) -> tuple[NDArray, ...]:  # fmt: skip
    """A compiled elementwise kernel over arrays of any (common) shape."""
    import numpy as np

    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in arrays))
    results = kernel(*(np.ascontiguousarray(a.ravel()) for a in arrays), *parameters)
    return tuple(r.reshape(arrays[0].shape) for r in results)


@register
@dataclass(frozen=True)
class Haggstrom:
    """Häggström: rho and eta both scaled by (f(p) + alpha) / (1 + alpha) (paper eq. 2-4)."""

    beta: float = 2e5
    alpha: float = 0.01
    name: ClassVar[str] = "haggstrom"
    complementarity: ClassVar[bool] = False
    kernel_code: ClassVar[int | None] = _model_codes.HAGGSTROM
    starts_full_film: ClassVar[bool] = False
    # Continuation (docs/model.md 3.9): beta lowered geometrically by this factor from a transition
    # as wide as the pressures; small beta makes the density front steep and Newton slow or divergent.
    CONTINUATION_FACTOR: ClassVar[float] = 3.0

    def __post_init__(self) -> None:
        if not (self.beta > 0 and math.isfinite(self.beta)):
            raise ValueError(f"beta = {self.beta!r} is not allowed: expected a positive pressure [Pa]")
        if not 0 < self.alpha < 1:
            raise ValueError(f"alpha = {self.alpha!r} is not allowed: expected in (0, 1)")

    @classmethod
    def from_parameters(cls, parameters: Any, pressure_scale: float) -> Haggstrom:
        return cls(beta=float(parameters.beta), alpha=float(parameters.alpha))

    def fill(self, pressure: NDArray) -> tuple[NDArray, NDArray]:
        from hifi_solver._kernels import pressure_fill

        return _compiled(lambda p: pressure_fill(self.kernel_code, p, self.beta, self.alpha), pressure)

    def viscosity_factor(self, pressure: NDArray, fill: NDArray) -> tuple[NDArray, NDArray]:
        return self.fill(pressure)  # the viscosity scales with the density

    def continuation(self, pressure_scale: float) -> tuple[Haggstrom, ...]:
        import numpy as np

        start = max(4.0 * pressure_scale, 10.0 * self.beta)
        count = max(2, math.ceil(math.log(start / self.beta) / math.log(self.CONTINUATION_FACTOR)) + 1)
        return tuple(Haggstrom(beta=float(beta), alpha=self.alpha) for beta in np.geomspace(start, self.beta, count))


@register
@dataclass(frozen=True)
class LinearComplementarity:
    """Mass-conserving complementarity (JFO): p >= 0, theta <= 1, p (1 - theta) = 0.

    ``pressure_scale`` [Pa] makes the Fischer-Burmeister arguments p / p_scale and 1 - theta
    of the same size; it changes the iterations, not the solution.
    """

    pressure_scale: float = 1e6
    name: ClassVar[str] = "lcp"
    complementarity: ClassVar[bool] = True
    kernel_code: ClassVar[int | None] = _model_codes.LCP
    starts_full_film: ClassVar[bool] = False

    @classmethod
    def from_parameters(cls, parameters: Any, pressure_scale: float) -> LinearComplementarity:
        return cls(pressure_scale=float(pressure_scale))

    def fill(self, pressure: NDArray) -> tuple[NDArray, NDArray]:
        raise TypeError("the LCP fill is an unknown of its own, not a function of the pressure")

    def viscosity_factor(self, pressure: NDArray, fill: NDArray) -> tuple[NDArray, NDArray]:
        import numpy as np

        fill = np.asarray(fill, dtype=float)
        return fill, np.zeros_like(fill)

    def continuation(self, pressure_scale: float) -> tuple[()]:
        return ()

    def fischer_burmeister(self, pressure: NDArray, fill: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """phi(a, b) = a + b - sqrt(a^2 + b^2), a = p / p_scale, b = 1 - theta, and d phi/dp, d phi/dtheta.

        At a = b = 0, where phi is not differentiable, the element (1 - 1/sqrt2) of the
        generalised Jacobian is taken for both arguments.
        """
        from hifi_solver._kernels import fischer_burmeister

        return _compiled(fischer_burmeister, pressure, fill, parameters=(self.pressure_scale,))

    def complementarity_magnitude(self, pressure: NDArray, fill: NDArray) -> NDArray:
        """|a| + |b| + sqrt(a^2 + b^2): the size of the terms that cancel in a Fischer-Burmeister
        row, which bounds its round-off (hifi_solver.film.reynolds.ROUNDOFF_FACTOR)."""
        import numpy as np

        a = np.asarray(pressure, dtype=float) / self.pressure_scale
        b = 1.0 - np.asarray(fill, dtype=float)
        return np.abs(a) + np.abs(b) + np.hypot(a, b)


@register
@dataclass(frozen=True)
class HalfSommerfeld:
    """Full-film (linear) Reynolds; negative pressures are dropped from loads only. Not mass conserving."""

    name: ClassVar[str] = "half_sommerfeld"
    complementarity: ClassVar[bool] = False
    kernel_code: ClassVar[int | None] = _model_codes.HALF_SOMMERFELD
    starts_full_film: ClassVar[bool] = True  # its solution, exactly

    @classmethod
    def from_parameters(cls, parameters: Any, pressure_scale: float) -> HalfSommerfeld:
        return cls()

    def fill(self, pressure: NDArray) -> tuple[NDArray, NDArray]:
        import numpy as np

        return np.ones_like(pressure), np.zeros_like(pressure)

    def viscosity_factor(self, pressure: NDArray, fill: NDArray) -> tuple[NDArray, NDArray]:
        return self.fill(pressure)

    def continuation(self, pressure_scale: float) -> tuple[()]:
        return ()
