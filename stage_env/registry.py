"""The learning laws' registry: one ``Scheme`` record per law, and every caller asks it.

A scheme is the feedback alone (``pi``), a PD-type learning law of the paper (``ilc``,
``ilc+ccilc``, ``ilc+nlccilc``: ``stage_env.schemes``) or a norm-optimal reference law
(``noilc``, ``ccnoilc``: ``stage_env.noilc``). What the rest of the project needs to know of a
law is here: its family, whether it learns across the path (cross-coupled) and with the
nonlinear gain, the parameters it takes (``params_type``), the action components its
parameters map to, and whether the lockstep baseline may run it. Callers read those
(``get_scheme(name).cross_coupled``) instead of comparing names, so a law is added with one
``register`` call and its kernels:

>>> from stage_env.registry import Scheme, get_scheme, register
>>> get_scheme("ilc+ccilc").cross_coupled, get_scheme("noilc").norm_optimal
(True, True)

A PD-type scheme's compiled update is the one of ``schemes._update_row``, chosen by its code
(``Scheme.code``: 0 the error alone, 1 the contour error's PD term too, 2 that term with the
nonlinear gain); a norm-optimal scheme is solved by ``noilc``'s sweeps, cross-coupled or per
axis.
"""

from __future__ import annotations

from dataclasses import dataclass

from .gains import GainSet, NormOptimalWeights

__all__ = ["FAMILIES", "Scheme", "get_scheme", "register", "scheme_names", "unregister"]

#: the families of laws: the feedback alone, the paper's PD-type learning, norm-optimal ILC
FAMILIES = ("pi", "pd", "norm_optimal")


@dataclass(frozen=True)
class Scheme:
    """One learning law.

    Attributes
    ----------
    name : str
        What the command line, the task files and the environments call it.
    label : str
        Its name in tables and figures (the paper's).
    family : {"pi", "pd", "norm_optimal"}
        The feedback alone; a PD-type learning law (``GainSet``); a norm-optimal law
        (``NormOptimalWeights``).
    cross_coupled : bool
        Whether it learns from the contour error across the path (CCILC's term; for a
        norm-optimal law, the contour error's weight ``w_c``).
    nonlinear : bool
        Whether the contour term has the nonlinear gain ``Phi(eps)`` (``alpha``, ``delta_um``).
    baseline : bool
        Whether the lockstep baseline of the environments may run it.
    weight_actions : tuple
        A norm-optimal law's action: ``(weight, scale, knee / low end, high end)`` per component
        (``params``' module docstring).
    fixed_weights : tuple of str
        A norm-optimal law's error weights that its action holds at 1 (scaling every weight
        does not change the cost's minimiser).
    """

    name: str
    label: str
    family: str
    cross_coupled: bool = False
    nonlinear: bool = False
    baseline: bool = False
    weight_actions: tuple[tuple[str, str, float, float], ...] = ()
    fixed_weights: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"scheme {self.name!r}: family must be one of {', '.join(FAMILIES)}, "
                             f"got {self.family!r}")
        if self.nonlinear and not self.cross_coupled:
            raise ValueError(f"scheme {self.name!r}: the nonlinear gain is the contour term's")
        if self.family == "pi" and (self.cross_coupled or self.baseline):
            raise ValueError(f"scheme {self.name!r}: the feedback alone learns nothing")
        if (self.family == "norm_optimal") != bool(self.weight_actions):
            raise ValueError(f"scheme {self.name!r}: a norm-optimal law, and only one, has "
                             "weight_actions")

    @property
    def learns(self) -> bool:
        """Whether it has a learned input (every family but the feedback alone)."""
        return self.family != "pi"

    @property
    def pd(self) -> bool:
        """Whether it is a PD-type law (``GainSet``, ``schemes``' compiled update)."""
        return self.family == "pd"

    @property
    def norm_optimal(self) -> bool:
        """Whether it is a norm-optimal law (``NormOptimalWeights``, ``noilc``'s sweeps)."""
        return self.family == "norm_optimal"

    @property
    def params_type(self) -> type:
        """Its parameter record: ``NormOptimalWeights`` for a norm-optimal law, else
        ``GainSet`` (the feedback alone reads a gain set's Q filter, as a placeholder)."""
        return NormOptimalWeights if self.norm_optimal else GainSet

    @property
    def code(self) -> int:
        """The compiled PD update's code (``schemes._update_row``, the fused step): 0 the
        error's learning alone, 1 with the contour error's PD term, 2 with its nonlinear gain;
        -1 for the other families."""
        if not self.pd:
            return -1
        return 2 if self.nonlinear else int(self.cross_coupled)

    @property
    def gain_actions(self) -> int:
        """A PD-type law's gain components of the action, before ``ki`` (``params.ACTION_NAMES``:
        kp, kd and the Q cutoff; kp_eps and kd_eps when cross-coupled; alpha and delta_um with
        the nonlinear gain); 0 for the other families."""
        if not self.pd:
            return 0
        return 5 + 2 * self.cross_coupled + 2 * self.nonlinear


_REGISTRY: dict[str, Scheme] = {}


def register(scheme: Scheme) -> Scheme:
    """Add ``scheme`` to the registry (``ValueError`` if its name is taken); returns it."""
    if scheme.name in _REGISTRY:
        raise ValueError(f"scheme {scheme.name!r} is registered already")
    _REGISTRY[scheme.name] = scheme
    return scheme


def unregister(name: str) -> None:
    """Remove the scheme ``name`` (for tests that register a scheme of their own)."""
    _REGISTRY.pop(name, None)


def scheme_names(*families: str, baseline: bool | None = None) -> tuple[str, ...]:
    """The registered schemes' names, in the order registered: of ``families`` (default:
    every family), and with ``baseline`` True, only those the baseline may run."""
    return tuple(s.name for s in _REGISTRY.values()
                 if (not families or s.family in families)
                 and (baseline is None or s.baseline == baseline))


def get_scheme(name: str) -> Scheme:
    """The scheme ``name``; ``ValueError`` naming every registered scheme if there is none."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown scheme {name!r}; choose one of {', '.join(_REGISTRY)}") from None


_Q_ACTION = ("q_cutoff_hz", "log", 100.0, 5000.0)
_W_DU_ACTION = ("w_du", "log", 1e-6, 1.0)
for _s in (
    Scheme("pi", "PI", "pi"),
    Scheme("ilc", "ILC", "pd", baseline=True),
    Scheme("ilc+ccilc", "ILC & CCILC", "pd", cross_coupled=True),
    Scheme("ilc+nlccilc", "ILC & nonlinear CCILC", "pd", cross_coupled=True, nonlinear=True),
    Scheme("noilc", "norm-optimal ILC (reference)", "norm_optimal", baseline=True,
           weight_actions=(_W_DU_ACTION, _Q_ACTION), fixed_weights=("w_e",)),
    Scheme("ccnoilc", "cross-coupled NO-ILC (reference)", "norm_optimal", cross_coupled=True,
           baseline=True, weight_actions=(_W_DU_ACTION, ("w_c", "log1p", 0.01, 10.0), _Q_ACTION),
           fixed_weights=("w_x", "w_y")),
):
    register(_s)
