"""Desired dynamics ẏ = Ψ(y) for the trailer centre, with symbolic Lie derivatives.

A field is a pair of sympy expressions in ``y1, y2`` and named parameters. From
it we derive once, symbolically (sympy), everything the rest of the project
needs, then compile each for floats and for intervals (:mod:`followset.symbolic`):

* ``psi``  = Ψ(y) = L_Ψ y                            (first derivative of y along the flow)
* ``lie2`` = L²_Ψ y = JΨ(y)·Ψ(y)                     (second derivative, Prop. 3 input)
* ``lie3`` = L³_Ψ y = J(L²_Ψ y)·Ψ(y)                 (third derivative, for input constraints)
* ``jacobian`` JΨ and ``hessian`` ∂²Ψ_i/∂y_j∂y_k     (the tracking controller β)
* ``curvature_terms``: det(Ψ, L²_Ψ y) and |Ψ|²        (streamline curvature κ = det/|Ψ|³)
* ``flat_terms``: [|Ψ|², Ψ·L²Ψ, det(Ψ, L²Ψ), Ψ·L³Ψ, det(Ψ, L³Ψ)] (the steady flat inputs,
  docs/design/shield_proof.md §2.1; :mod:`followset.envelope`, ``ActuatorEnvelope``)
* ``d3psi``: ∂³Ψ_i/∂y_j∂y_k∂y_l                       (ZOH disturbance bound, design §3.3)

:class:`ConstantSpeed` wraps any field as Ψ_v = v·Ψ/|Ψ| (same streamlines, trailer speed v).

Parameters stay sympy symbols during the derivation and are passed as exact
floats at evaluation time, so no float arithmetic happens inside sympy.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Mapping

import numpy as np
import sympy as sp

from . import interval as ia
from .formula import MAX_DIGITS, FormulaError, parse_formula
from .expr_ir import Program, compose, gradient, translate
from .symbolic import SUPPORTED_FUNCTIONS, compile_float_program, compile_interval_program

__all__ = ["VectorField", "VanDerPol", "Loiter", "SympyField", "ConstantSpeed", "Y1", "Y2", "field_from_dict",
           "param_symbols", "LieSeries"]

Y1, Y2 = sp.symbols("y1 y2", real=True)

#: extra symbols of derived quantities that take more than the field's parameters
_L2, _T2 = sp.symbols("ell_sq tan_sq", positive=True)
_EXTRA_ARGS = {"hitch_poly": (_L2, _T2), "hitch_poly/grad": (_L2, _T2)}


class VectorField:
    """Base class: subclasses define :meth:`_symbolic` and are frozen dataclasses.

    All float methods take ``y`` of shape (..., 2) and return arrays with the same
    leading shape. Interval methods take a pair ``(Y1, Y2)`` of
    :class:`~followset.interval.Interval` (a batch of boxes).
    """

    #: parameter names, in the order they are passed to compiled functions
    _param_names: tuple[str, ...] = ()

    # -- to override --------------------------------------------------------
    def _symbolic(self, p: Mapping[str, sp.Symbol]) -> tuple[sp.Expr, sp.Expr]:
        raise NotImplementedError

    # -- derived symbolic quantities (cached per class and parameter names) ---
    @property
    def param_values(self) -> tuple[float, ...]:
        """The parameter values, in the order compiled functions take them (after y1, y2)."""
        return tuple(float(getattr(self, n)) for n in self._param_names)

    @property
    def structure_key(self):
        """Hashable key of the field's symbolic structure (type, parameter names, formulas), not of its
        parameter values: fields with equal keys share derivations and compiled code."""
        return (type(self), self._param_names, self._structure_key())

    _param_values = param_values
    _key = structure_key

    @property
    def param_intervals(self) -> tuple:
        """The parameter values as degenerate intervals (:class:`~followset.interval.Interval`): what the
        compiled interval functions take. An operation between two parameters (mu·speed, scale²) is then rounded
        outward like every other one; given floats, it would be rounded to nearest, and the result would enclose
        the field of parameters half an ulp off (a parameter-only output, e.g. a constant component, not at all)."""
        return tuple(ia.Interval(np.float64(v)) for v in self._param_values)

    def _structure_key(self):
        return None

    @property
    def symbols(self) -> tuple[sp.Symbol, ...]:
        return (Y1, Y2, *param_symbols(self._param_names))

    @property
    def expressions(self) -> "_Derivations":
        """Derived sympy expressions by name (psi, jacobian, hessian, lie2, lie3,
        curvature_terms, hitch_poly, and '<name>/grad': the symbolic reference of the compiled forward-mode
        gradient), derived on first use."""
        return _derive(self)

    def sympy_psi(self, substitute: bool = True) -> tuple[sp.Expr, sp.Expr]:
        """Ψ as sympy expressions in y1, y2 (parameters substituted as exact rationals)."""
        e = self.expressions["psi"]
        if not substitute:
            return tuple(e)
        subs = {s: sp.Rational(v) for s, v in zip(param_symbols(self._param_names),
                                                  self._param_values)}
        return tuple(sp.sympify(x, strict=True).subs(subs) for x in e)   # strict: never parses text

    # -- float evaluation ------------------------------------------------------
    def _eval_float(self, name: str, y) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        if y.shape[-1:] != (2,):
            raise ValueError(f"y must have shape (..., 2), got {y.shape}")
        fn = _compiled(self, name, "float")
        out = fn(y[..., 0], y[..., 1], *self._param_values)
        return np.stack(out, axis=-1)

    def __call__(self, y) -> np.ndarray:
        """Ψ(y), shape (..., 2)."""
        return self._eval_float("psi", y)

    psi = __call__

    def lie2(self, y) -> np.ndarray:
        """L²_Ψ y = JΨ·Ψ, shape (..., 2): ÿ along the flow."""
        return self._eval_float("lie2", y)

    def lie3(self, y) -> np.ndarray:
        """L³_Ψ y, shape (..., 2): y⃛ along the flow."""
        return self._eval_float("lie3", y)

    def jacobian(self, y) -> np.ndarray:
        """JΨ(y)[i, j] = ∂Ψ_i/∂y_j, shape (..., 2, 2)."""
        out = self._eval_float("jacobian", y)
        return out.reshape(out.shape[:-1] + (2, 2))

    def hessian(self, y) -> np.ndarray:
        """H[i, j, k] = ∂²Ψ_i/∂y_j∂y_k, shape (..., 2, 2, 2)."""
        out = self._eval_float("hessian", y)
        return out.reshape(out.shape[:-1] + (2, 2, 2))

    def d3psi(self, y) -> np.ndarray:
        """D[i, j, k, l] = ∂³Ψ_i/∂y_j∂y_k∂y_l, shape (..., 2, 2, 2, 2)."""
        out = self._eval_float("d3psi", y)
        return out.reshape(out.shape[:-1] + (2, 2, 2, 2))

    def curvature(self, y) -> np.ndarray:
        """Signed curvature κ = det(Ψ, L²_Ψ y)/|Ψ|³ of the streamline through y."""
        det, n2 = np.moveaxis(self._eval_float("curvature_terms", y), -1, 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            return det / n2**1.5

    def tape(self, names: tuple[str, ...] = ("psi", "jacobian", "hessian")):
        """The named quantities as one :class:`followset.tape.Tape` (parameters bound), for numba kernels.

        Default: Ψ (2), JΨ (4, row-major) and HΨ (8, index i·4 + j·2 + k): the 14
        values the tracking controller β needs (:func:`followset.controller.beta_row`).
        """
        from .tape import compile_tape
        key = (self._key, tuple(names), "tape", self._param_values)
        t = _COMPILED.get(key)
        if t is None:
            d = _derive(self)
            exprs = [e for n in names for e in d[n]]
            consts = dict(zip(param_symbols(self._param_names), self._param_values))
            t = _COMPILED[key] = compile_tape(exprs, (Y1, Y2), consts)
        return t

    # -- interval evaluation --------------------------------------------------
    def interval(self, name: str, y1: ia.Interval, y2: ia.Interval, *extra) -> tuple[ia.Interval, ...]:
        """Natural interval extension of the named quantity over boxes (y1, y2)."""
        fn = _compiled(self, name, "interval")
        return fn(y1, y2, *self.param_intervals, *extra)

    def interval_centered(self, name: str, y1: ia.Interval, y2: ia.Interval, *extra):
        """Mean-value form f(m) + ∇f(Y)·(Y - m), intersected with the natural form.

        The gradient '<name>/grad' is the forward-mode derivative of the quantity's own program
        (:func:`followset.expr_ir.gradient`), so both forms enclose the same real function: their
        intersection does too, and is tighter than either (quadratic overestimation in the box width
        instead of linear).
        """
        nat = self.interval(name, y1, y2, *extra)
        grads = self.interval(name + "/grad", y1, y2, *extra)
        m1, m2 = ia.Interval(y1.mid), ia.Interval(y2.mid)
        at_mid = self.interval(name, m1, m2, *extra)
        d1, d2 = y1 - m1, y2 - m2
        out = []
        for k, (n, c) in enumerate(zip(nat, at_mid)):
            mv = c + grads[2 * k] * d1 + grads[2 * k + 1] * d2
            lo = np.maximum(n.lo, mv.lo)
            hi = np.minimum(n.hi, mv.hi)
            out.append(ia.Interval(lo, hi))
        return tuple(out)

    # -- misc -------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {"type": type(self).__name__}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            d[f.name] = list(v) if isinstance(v, tuple) else v
        return d

    def lie_series(self, order: int, substitute: bool = False) -> LieSeries:
        """f^[0..order+1] = L^k_Ψ y / k! and ∂f^[1..order]/∂y (:class:`LieSeries`), derived once and cached.

        ``substitute=False``: the parameters stay symbols and the Lie derivatives stay
        trees (what the batched interval engine evaluates: small to derive, any field).
        ``substitute=True``: the parameters enter as their exact binary rationals (no float
        rounding inside sympy) and every L^k_Ψ y is expanded (compact polynomials for
        straight-line scalar code; for polynomial fields, where expansion stays small).
        """
        if isinstance(order, bool) or not isinstance(order, int) or order < 1:
            raise ValueError(f"lie_series: parameter 'order' must be an int >= 1, got {order!r}")
        key = (self._key, order, bool(substitute), self._param_values if substitute else None)
        out = _LIE.get(key)
        if out is None:
            psi = sp.Matrix(self.expressions["psi"])
            if substitute:
                psi = psi.subs({s: sp.Rational(v) for s, v in zip(param_symbols(self._param_names),
                                                                   self._param_values)})
            y = sp.Matrix([Y1, Y2])
            lie = [y, psi]
            for _ in range(2, order + 2):          # L^{k+1}_Ψ y = J(L^k_Ψ y)·Ψ
                nxt = lie[-1].jacobian(y) * psi
                lie.append(sp.expand(nxt) if substitute else nxt)
            co = [lie[k] / sp.factorial(k) for k in range(order + 2)]
            jac = tuple(tuple(sp.diff(co[k][i], v) for i in range(2) for v in (Y1, Y2)) for k in range(1, order + 1))
            out = _LIE[key] = LieSeries(order, tuple((c[0], c[1]) for c in co), jac,
                                        (Y1, Y2) if substitute else self.symbols)
        return out

    def without_speed(self) -> "VectorField":
        """The same field with unit speed (time scaling only)."""
        return dataclasses.replace(self, speed=1.0)

    def rotation_center(self) -> tuple[float, float] | None:
        """A point c [m] about which Ψ is equivariant under every rotation R, Ψ(c + R·p) = R·Ψ(c + p) for all p,
        or None (the default: no symmetry claimed). A claim of the field's class, from its formula (never read
        from a file); the tail proof uses it to bound a cell by its range of radii |y − c| alone
        (:func:`followset.error_set.radial_zoh_bound`). Each class returning a centre is tested for
        equivariance of Ψ, JΨ, HΨ and ∂³Ψ (``tests/test_fields.py``)."""
        return None

    # -- limit cycle: the one finder (followset.cycles) ----------------------------
    def cycle_point(self) -> np.ndarray | None:
        """A point (2,) of Ψ's attracting limit cycle, or None when none is known
        (:func:`followset.cycles.cycle_point`: analytic for Loiter, RK4 for Van der Pol)."""
        from .cycles import cycle_point
        return cycle_point(self)

    def limit_cycle(self, n_periods: float = 1.0, dt: float | None = None) -> np.ndarray:
        """Points (K, 2) of Ψ's limit cycle over ``n_periods`` periods from :meth:`cycle_point`
        (:func:`followset.cycles.limit_cycle`; raises :class:`~followset.cycles.NoKnownCycleError`
        when the field has no known cycle)."""
        from .cycles import limit_cycle
        return limit_cycle(self, n_periods, dt)


@functools.lru_cache(maxsize=None)
def param_symbols(names: tuple[str, ...]) -> tuple[sp.Symbol, ...]:
    """The sympy symbols (``p_<name>``, real) standing for a field's parameters ``names`` in its derivations."""
    return tuple(sp.Symbol(f"p_{n}", real=True) for n in names)


@dataclasses.dataclass(frozen=True)
class LieSeries:
    """The Taylor coefficients of the flow of ẏ = Ψ(y), symbolically (:meth:`VectorField.lie_series`).

    ``coefficients[k]`` = f^[k] = L^k_Ψ y / k! (a pair of sympy expressions, k = 0..order+1:
    f^[0] = y, f^[1] = Ψ, L^{k+1}_Ψ y = J(L^k_Ψ y)·Ψ), so y(t) = Σ_k t^k f^[k](y(0)) along
    the flow; ``jacobians[k - 1]`` = ∂f^[k]/∂y row-major (∂f_1/∂y1, ∂f_1/∂y2, ∂f_2/∂y1, ∂f_2/∂y2),
    k = 1..order (the variational equation's coefficients, for the mean-value step of a
    Lohner integrator). ``symbols`` are the expressions' free symbols in argument order:
    (y1, y2) when the parameters were substituted, else (y1, y2, *parameter symbols).
    """

    order: int
    coefficients: tuple[tuple[sp.Expr, sp.Expr], ...]
    jacobians: tuple[tuple[sp.Expr, sp.Expr, sp.Expr, sp.Expr], ...]
    symbols: tuple[sp.Symbol, ...]


_LIE: dict = {}


_DERIVED: dict = {}
_COMPILED: dict = {}


def _tidy(e: sp.Expr) -> sp.Expr:
    """Expand polynomials (cheap, CSE-friendly); leave rational expressions as trees.

    Expanding a rational field's L³_Ψ y (Loiter) produces millions of terms; CSE
    on the unexpanded tree is both faster and smaller.
    """
    return sp.expand(e) if e.is_polynomial(Y1, Y2) else e


class _Derivations:
    """Symbolic quantities of one field, derived on first use and cached."""

    def __init__(self, field: VectorField):
        psyms = param_symbols(field._param_names)
        p1, p2 = field._symbolic(dict(zip(field._param_names, psyms)))
        self._psi = sp.Matrix([p1, p2])
        self._y = sp.Matrix([Y1, Y2])
        self._cache: dict[str, list[sp.Expr]] = {}

    def _matrix(self, name: str) -> sp.Matrix:
        return sp.Matrix(self._inner(name))

    def _inner(self, name: str) -> list[sp.Expr]:
        """A quantity as the derivations build on it (:class:`_ConstantSpeedDerivations`: unsubstituted)."""
        return self[name]

    def _build(self, name: str) -> list[sp.Expr]:
        psi, y = self._psi, self._y
        if name == "psi":
            return list(psi)
        if name == "jacobian":
            return list(psi.jacobian(y))
        # higher derivatives one order at a time from the lower one (sympy's n-fold rule on a product
        # re-derives every factor for each order, and simplifies the result: 5x slower)
        if name == "hessian":  # ∂²Ψ_i/∂y_j∂y_k at i·4 + j·2 + k
            jac = self._inner("jacobian")
            return [sp.diff(jac[2 * i + j], y[k]) for i in range(2) for j in range(2) for k in range(2)]
        if name == "d3psi":  # third derivatives ∂³Ψ_i/∂y_j∂y_k∂y_l at i·8 + j·4 + k·2 + l (ZOH bound, error_set)
            hess = self._inner("hessian")
            return [sp.diff(hess[4 * i + 2 * j + k], y[l]) for i in range(2) for j in range(2) for k in range(2)
                    for l in range(2)]
        if name == "lie2":   # L²_Ψ y = JΨ·Ψ
            return [_tidy(e) for e in psi.jacobian(y) * psi]
        if name == "lie3":   # L³_Ψ y = J(L²_Ψ y)·Ψ
            return [_tidy(e) for e in self._matrix("lie2").jacobian(y) * psi]
        if name == "curvature_terms":
            l2 = self._inner("lie2")
            return [_tidy(psi[0] * l2[1] - psi[1] * l2[0]), _tidy(psi[0] ** 2 + psi[1] ** 2)]
        if name == "hitch_poly":
            # hitch bound without division: ℓ²·det² − tan²θ·|Ψ|⁶ ≤ 0  ⇔  |ℓκ| ≤ tan θ
            # (L²Ψ, det and |Ψ|² kept as products, not expanded: tighter interval forms)
            l2 = psi.jacobian(y) * psi
            det = psi[0] * l2[1] - psi[1] * l2[0]
            n2 = psi[0] ** 2 + psi[1] ** 2
            return [_L2 * det**2 - _T2 * n2**3]
        if name == "flat_terms":
            # [n², p2, d2, p3, d3] of design §2.1 (n² = |Ψ|², p_k = Ψ·L^kΨ, d_k = det(Ψ, L^kΨ)): L²Ψ = JΨ·Ψ and
            # L³Ψ = J(L²Ψ)·Ψ kept as unexpanded products (like hitch_poly: tighter interval forms, small trees)
            l2 = psi.jacobian(y) * psi
            l3 = l2.jacobian(y) * psi
            return [psi[0] ** 2 + psi[1] ** 2, psi[0] * l2[0] + psi[1] * l2[1], psi[0] * l2[1] - psi[1] * l2[0],
                    psi[0] * l3[0] + psi[1] * l3[1], psi[0] * l3[1] - psi[1] * l3[0]]
        if name.endswith("/grad"):
            return [sp.diff(e, v) for e in self._inner(name[:-5]) for v in (Y1, Y2)]
        raise KeyError(f"unknown derived quantity {name!r}")

    def __getitem__(self, name: str) -> list[sp.Expr]:
        out = self._cache.get(name)
        if out is None:
            out = self._build(name)
            self._cache[name] = out
        return out

    def __contains__(self, name: str) -> bool:
        try:
            self[name]
        except KeyError:
            return False
        return True


class _ConstantSpeedDerivations(_Derivations):
    """Derivations of Ψ_v = v·Ψ/√(Ψ1² + Ψ2²) (:class:`ConstantSpeed`) by the chain rule on opaque Ψ
    (``normalize=False``: of Ψ itself, for the quantities of :data:`_CHAIN_RULE_QUANTITIES`).

    Differentiating v·Ψ/√(Ψ·Ψ) with Ψ written out makes sympy repeat and re-simplify the base's
    expressions in every term (the hessian of a Loiter's Ψ_v: 11 s to derive, 108-160 s to compile its
    gradient). Here Ψ1, Ψ2 are undefined sympy functions of (y1, y2) while deriving, so every quantity is a
    short expression in Ψ's partial derivatives; :meth:`__getitem__` then replaces each ∂^kΨ_i/∂y... by the
    base's own derivative (the same real function), which the compiler's CSE evaluates once.
    """

    def __init__(self, field: VectorField, normalize: bool = True):
        base = field.base if normalize else field
        psyms = dict(zip(field._param_names, param_symbols(field._param_names)))
        prefix = "base_" if normalize else ""
        e = base._symbolic({n: psyms[prefix + n] for n in base._param_names})
        fs = (sp.Function("base_psi1"), sp.Function("base_psi2"))
        A = [f(Y1, Y2) for f in fs]
        self._base_exprs = {fs[0]: e[0], fs[1]: e[1]}
        self._diffs: dict = {}
        if normalize:
            k = psyms["speed"] / sp.sqrt(A[0] ** 2 + A[1] ** 2)     # Ψ_v = v·Ψ/|Ψ|
            self._psi = sp.Matrix([k * A[0], k * A[1]])
        else:                                                      # Ψ itself, opaque (flat_terms)
            self._psi = sp.Matrix(A)
        self._y = sp.Matrix([Y1, Y2])
        self._cache = {}
        self._raw: dict[str, list[sp.Expr]] = {}

    def _inner(self, name: str) -> list[sp.Expr]:
        out = self._raw.get(name)
        if out is None:
            out = self._raw[name] = self._build(name)
        return out

    def _base_derivative(self, atom) -> sp.Expr:
        """The base's expression for Ψ_i(y1, y2) or one of its partial derivatives (memoized)."""
        out = self._diffs.get(atom)
        if out is None:
            if isinstance(atom, sp.Derivative):
                # one variable at a time, from the memoized lower derivative: ∂²Ψ/∂y1∂y2 reuses ∂Ψ/∂y1
                # (sympy's n-fold Leibniz rule on a product re-derives every factor for each order)
                *lower, last = atom.variables
                fn = atom.expr
                prev = self._base_derivative(sp.Derivative(fn, *lower)) if lower else self._base_exprs[type(fn)]
                out = sp.diff(prev, last)
            else:
                out = self._base_exprs[type(atom)]
            self._diffs[atom] = out
        return out

    def __getitem__(self, name: str) -> list[sp.Expr]:
        out = self._cache.get(name)
        if out is None:
            raw = self._inner(name)
            atoms = set().union(*(x.atoms(sp.Derivative) for x in raw)) if raw else set()
            subs = {a: self._base_derivative(a) for a in atoms}
            subs.update({f(Y1, Y2): ex for f, ex in self._base_exprs.items()})
            # derivatives first (they contain Ψ_i(y1, y2) as their argument), then Ψ_i itself
            out = self._cache[name] = [x.xreplace(subs) for x in raw]
        return out

    def program(self, name: str, symbols: tuple) -> Program:
        """The named quantity as one program (:mod:`followset.expr_ir`) built in two stages (CSE of the
        substituted trees is slow: 93 s for a Loiter's hessian/grad): stage 1 computes the base's partial
        derivatives the quantity uses, stage 2 the short chain-rule expression with those values as extra
        inputs, composed (:func:`~followset.expr_ir.compose`: stage 1's outputs feed stage 2). Same real function
        as ``self[name]``. (A '<name>/grad' is compiled from the program of <name> by :func:`_program`.)
        ``symbols``: the arguments (y1, y2, *params, *extra)."""
        raw = self._inner(name)
        atoms = set().union(*(x.atoms(sp.Derivative) for x in raw)) if raw else set()
        atoms = sorted(atoms, key=sp.default_sort_key) + [f(Y1, Y2) for f in self._base_exprs]
        dsyms = tuple(sp.Symbol(f"_cs_d{k}", real=True) for k in range(len(atoms)))
        table = dict(zip(atoms, dsyms))
        stage1 = translate([self._base_derivative(a) for a in atoms], symbols, owner=name)
        stage2 = translate([x.xreplace(table) for x in raw], tuple(symbols) + dsyms, owner=name)
        return compose(stage2, stage1, len(symbols))


#: quantities compiled through :class:`_ConstantSpeedDerivations` (opaque Ψ, ``normalize=False``) for every
#: field: their substituted trees are large for rational fields (Loiter's flat_terms: 10 s of CPU to compile)
_CHAIN_RULE_QUANTITIES = {"flat_terms"}
_OPAQUE: dict = {}


def _opaque(field: VectorField) -> "_ConstantSpeedDerivations":
    key = field._key
    d = _OPAQUE.get(key)
    if d is None:
        d = _OPAQUE[key] = _ConstantSpeedDerivations(field, normalize=False)
    return d


def _derive(field: VectorField) -> _Derivations:
    key = field._key
    d = _DERIVED.get(key)
    if d is None:
        cls = _ConstantSpeedDerivations if isinstance(field, ConstantSpeed) else _Derivations
        d = _DERIVED[key] = cls(field)
    return d


def _program(field: VectorField, name: str, symbols: tuple) -> Program:
    """The named quantity of ``field`` as a program of ``symbols`` (:mod:`followset.expr_ir`): a '<name>/grad'
    by forward mode on the program of <name> (:func:`~followset.expr_ir.gradient`), and so d3psi from the
    hessian's (the third derivatives of a Loiter at constant speed cost 0.75 s of sympy otherwise); through the
    chain rule on opaque Ψ for :class:`ConstantSpeed` and :data:`_CHAIN_RULE_QUANTITIES`; else the translation
    of the derived sympy expressions (the symbolic forms stay the reference: ``field.expressions``)."""
    if name.endswith("/grad"):   # no sympy derivative: a Loiter's hessian/grad took 0.7 s that way, now 0.03 s
        return gradient(_program(field, name[:-5], symbols), owner=f"{name} of {type(field).__name__}")
    if name == "d3psi":          # ∂³Ψ_i/∂y_j∂y_k∂y_l at i·8 + j·4 + k·2 + l is ∂/∂y_l of hessian[i·4 + j·2 + k]
        return gradient(_program(field, "hessian", symbols), owner=f"d3psi of {type(field).__name__}")
    d = _derive(field)
    if isinstance(d, _ConstantSpeedDerivations):
        return d.program(name, symbols)
    if name in _CHAIN_RULE_QUANTITIES:
        return _opaque(field).program(name, symbols)
    return translate(d[name], symbols, owner=f"{name} of {type(field).__name__}")


def _compiled(field: VectorField, name: str, backend: str) -> Callable:
    key = (field._key, name, backend)
    fn = _COMPILED.get(key)
    if fn is None:
        symbols = field.symbols + _EXTRA_ARGS.get(name, ())
        prog = _program(field, name, symbols)
        fn = _COMPILED[key] = (compile_float_program if backend == "float" else compile_interval_program)(prog)
    return fn


def _check_finite(owner: str, **values):
    """Each value must be a finite real number; errors name the parameter (hostile files: no traceback)."""
    for name, v in values.items():
        try:   # text and booleans are refused, not converted: a number in a file is a JSON number
            arr = None if isinstance(v, (str, bytes, bool, np.bool_)) else np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.ndim != 0:
            raise ValueError(f"{owner}: parameter {name!r} must be a number, got {_short(v)}")
        if not np.isfinite(arr):
            raise ValueError(f"{owner}: parameter {name!r} must be finite, got {v!r}")


def _center(owner: str, v) -> tuple[float, float]:
    """``center`` as 2 finite floats; errors name the parameter."""
    try:
        bools = isinstance(v, (list, tuple)) and any(isinstance(c, (bool, np.bool_)) for c in v)
        arr = None if isinstance(v, (str, bytes)) or bools else np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}: parameter 'center' must be 2 finite coordinates, got {_short(v)}")
    return float(arr[0]), float(arr[1])


def _short(v, n: int = 80) -> str:
    """repr of a value for an error message, cut to ``n`` characters (values may come from hostile files)."""
    r = repr(v)
    return r if len(r) <= n else r[:n] + "..."


@functools.lru_cache(maxsize=64)
def _vdp_unit_period(mu: float) -> float:
    """Period [s] of ẍ − mu(1 − x²)ẋ + x = 0's limit cycle (float RK4, mu ≥ 2): the mean time between
    the last upward crossings of x = 0 after the transient. Float, not proven: it only sets horizons
    (viable set, cycle check), whose proofs do not depend on its accuracy."""
    T0 = (3 - 2 * math.log(2)) * mu + 2 * math.pi          # rough upper estimate, sets the step
    dt = T0 / 4000.0
    x, v, t = 2.0, 0.0, 0.0

    def f(x, v):
        return v, mu * (1 - x * x) * v - x

    crossings = []
    while len(crossings) < 6 and t < 60 * T0:
        k1 = f(x, v)
        k2 = f(x + 0.5 * dt * k1[0], v + 0.5 * dt * k1[1])
        k3 = f(x + 0.5 * dt * k2[0], v + 0.5 * dt * k2[1])
        k4 = f(x + dt * k3[0], v + dt * k3[1])
        xn = x + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        vn = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if x < 0.0 <= xn and t > 5 * T0:                   # upward crossing, interpolated
            crossings.append(t + dt * (-x) / (xn - x))
        x, v, t = xn, vn, t + dt
    if len(crossings) < 2:
        return T0
    return (crossings[-1] - crossings[0]) / (len(crossings) - 1)


@dataclasses.dataclass(frozen=True)
class VanDerPol(VectorField):
    """Van der Pol field around ``center``: with p = y - center,

    ṗ1 = speed·p2,  ṗ2 = speed·(−mu·(scale²·p1² − 1)·p2 − p1).

    ``scale`` = 0.1 is the paper's error equation (0.01·y1²); its limit cycle then
    spans about ±20 m. ``speed`` scales time only (same streamlines).
    """

    mu: float = 1.0          # [-]   nonlinearity
    scale: float = 0.1       # [1/m] spatial scale: cycle amplitude ≈ 2/scale
    center: tuple[float, float] = (0.0, 0.0)  # [m]
    speed: float = 1.0       # [-]   time scaling

    _param_names = ("mu", "scale", "cx", "cy", "speed")

    def __post_init__(self):
        object.__setattr__(self, "center", _center("VanDerPol", self.center))
        _check_finite("VanDerPol", mu=self.mu, scale=self.scale, speed=self.speed)
        if self.mu <= 0:
            raise ValueError(f"VanDerPol: parameter 'mu' must be > 0, got {self.mu}")
        if self.scale <= 0:
            raise ValueError(f"VanDerPol: parameter 'scale' must be > 0, got {self.scale}")
        if self.speed <= 0:
            raise ValueError(f"VanDerPol: parameter 'speed' must be > 0, got {self.speed}")

    @property
    def cx(self):
        return self.center[0]

    @property
    def cy(self):
        return self.center[1]

    @property
    def period(self) -> float:
        """Approximate limit-cycle period [s] (Van der Pol: ≈ 6.66 for mu = 1)."""
        mu = self.mu
        if mu < 2:  # regular perturbation series around the harmonic oscillator
            return 2 * math.pi * (1 + mu**2 / 16 - 5 * mu**4 / 3072) / self.speed
        # The relaxation limit (3 − 2 ln 2)·mu is only asymptotic (at mu = 2 it gives 3.2 s for a
        # true 7.6 s): measure the period of the unit oscillator instead (it does not depend on
        # scale or center; speed scales time).
        return _vdp_unit_period(float(mu)) / self.speed

    def _symbolic(self, p):
        q1, q2 = Y1 - p["cx"], Y2 - p["cy"]
        s = p["speed"]
        return s * q2, s * (-p["mu"] * (p["scale"] ** 2 * q1**2 - 1) * q2 - q1)


@dataclasses.dataclass(frozen=True)
class Loiter(VectorField):
    """A field whose limit cycle is the circle (center, radius), attracting from both sides.

    With p = y − center, r² = |p|²:
    Ψ = (speed/radius)·[±(−p2, p1) + gain·(radius² − r²)/(radius² + r²)·p].
    On the circle it is tangent with speed ``speed``; inside it points outward,
    outside inward. ``clockwise`` flips the direction of travel.
    """

    center: tuple[float, float] = (0.0, 0.0)  # [m]
    radius: float = 10.0     # [m]
    speed: float = 1.0       # [m/s] speed on the circle
    gain: float = 1.0        # [-]   radial attraction
    clockwise: bool = False

    _param_names = ("cx", "cy", "radius", "speed", "gain", "turn")

    def __post_init__(self):
        object.__setattr__(self, "center", _center("Loiter", self.center))
        _check_finite("Loiter", radius=self.radius, speed=self.speed, gain=self.gain)
        if not isinstance(self.clockwise, (bool, np.bool_)):
            raise ValueError(f"Loiter: parameter 'clockwise' must be true or false, got {_short(self.clockwise)}")
        for name in ("radius", "speed", "gain"):
            if getattr(self, name) <= 0:
                raise ValueError(f"Loiter: parameter {name!r} must be > 0, got {getattr(self, name)}")

    cx = VanDerPol.cx
    cy = VanDerPol.cy

    @property
    def turn(self) -> float:
        return -1.0 if self.clockwise else 1.0

    @property
    def period(self) -> float:
        return 2 * math.pi * self.radius / self.speed

    def rotation_center(self) -> tuple[float, float]:
        """``center``: Ψ = k·[±J·p + g(|p|²)·p] with J the quarter turn, which commutes with every rotation,
        and a radial gain g of |p|² only, so Ψ(c + R·p) = R·Ψ(c + p)."""
        return self.center

    def _symbolic(self, p):
        q1, q2 = Y1 - p["cx"], Y2 - p["cy"]
        r2 = q1**2 + q2**2
        R = p["radius"]
        radial = p["gain"] * (R**2 - r2) / (R**2 + r2)
        k = p["speed"] / R
        return k * (-p["turn"] * q2 + radial * q1), k * (p["turn"] * q1 + radial * q2)


@dataclasses.dataclass(frozen=True)
class SympyField(VectorField):
    """A user field from two formulas in ``y1``, ``y2``.

    ``SympyField("y2", "-(y1**2 - 1)*y2 - y1")``. Strings are read by
    :func:`followset.formula.parse_formula` (never evaluated; exact rationals:
    ``0.01`` is 1/100; errors are :class:`~followset.formula.FormulaError`, a
    ``ValueError``). Python code may also pass sympy expressions (or numbers): they
    are stored as their text, which must itself be a valid formula. ``speed``
    scales time.
    """

    psi1: str = "y2"
    psi2: str = "-y1"
    speed: float = 1.0

    _param_names = ("speed",)

    def __post_init__(self):
        for name in ("psi1", "psi2"):
            # stored as text that parse_formula reads back to the same tree (to_dict, manifests)
            object.__setattr__(self, name, str(_formula(name, getattr(self, name))))
        _check_finite("SympyField", speed=self.speed)
        if self.speed <= 0:
            raise ValueError(f"SympyField: parameter 'speed' must be > 0, got {self.speed}")
        # compile now so unsupported functions are reported at construction; the derivatives every
        # consumer needs (the controller's JΨ, HΨ) must compile too: Abs(y1) has sign(y1) there
        d = _derive(self)
        _compiled(self, "psi", "interval")
        bad = {type(f).__name__ for e in (*d["jacobian"], *d["hessian"]) for f in e.atoms(sp.Function)}
        bad -= set(SUPPORTED_FUNCTIONS)
        if bad:
            raise FormulaError(f"SympyField: the derivatives of ({_short(self.psi1)}, {_short(self.psi2)}) use "
                               f"{', '.join(sorted(bad))}, which cannot be compiled; supported functions: "
                               f"{', '.join(SUPPORTED_FUNCTIONS)}")

    def _structure_key(self):
        return (self.psi1, self.psi2)

    def _symbolic(self, p):
        e1 = parse_formula(self.psi1, _FORMULA_SYMBOLS, where="SympyField: psi1")
        e2 = parse_formula(self.psi2, _FORMULA_SYMBOLS, where="SympyField: psi2")
        return p["speed"] * e1, p["speed"] * e2


@dataclasses.dataclass(frozen=True)
class ConstantSpeed(VectorField):
    """Ψ_v = v·Ψ/|Ψ|: the streamlines of ``base`` travelled at the constant trailer speed v (design §2.1).

    ``base``: any field except a ConstantSpeed (nesting depth 1); ``speed`` v [m/s]: finite > 0.
    Ψ_v has the same streamlines as Ψ, hence the same curvature κ, γ up to x5, follow set and viable
    set; only the speed along them changes (|Ψ_v| = v wherever Ψ ≠ 0; undefined where Ψ = 0, where
    every derived quantity divides by zero: the float backend then gives inf/NaN, the interval backend
    the whole line). Its symbolic form wraps the base's expressions (parameters ``speed`` and
    ``base_<name>`` for each base parameter), so every derived quantity (lie2, lie3, hessian, d3psi,
    the tape) is derived from Ψ_v itself.
    """

    base: VectorField = None
    speed: float = 1.0       # [m/s] trailer speed v along the streamlines

    def __post_init__(self):
        if not isinstance(self.base, VectorField):
            raise ValueError(f"ConstantSpeed: parameter 'base' must be a VectorField, got {_short(self.base)}")
        if isinstance(self.base, ConstantSpeed):
            raise ValueError("ConstantSpeed: parameter 'base' must not be a ConstantSpeed (nesting depth 1), got "
                             f"ConstantSpeed(speed={self.base.speed!r})")
        _check_finite("ConstantSpeed", speed=self.speed)
        if self.speed <= 0:
            raise ValueError(f"ConstantSpeed: parameter 'speed' must be > 0 [m/s], got {self.speed!r}")
        object.__setattr__(self, "speed", float(self.speed))
        object.__setattr__(self, "_param_names",
                           ("speed",) + tuple("base_" + n for n in self.base._param_names))

    @property
    def param_values(self) -> tuple[float, ...]:
        """(v, *the base's parameter values), the order of ``_param_names``."""
        return (float(self.speed),) + tuple(self.base.param_values)

    _param_values = param_values

    def _structure_key(self):
        return self.base.structure_key

    def _symbolic(self, p):
        e1, e2 = self.base._symbolic({n: p["base_" + n] for n in self.base._param_names})
        k = p["speed"] / sp.sqrt(e1**2 + e2**2)        # Ψ_v = v·Ψ/|Ψ|
        return k * e1, k * e2

    def to_dict(self) -> dict:
        return {"type": "ConstantSpeed", "speed": float(self.speed), "base": self.base.to_dict()}

    def without_speed(self) -> "VectorField":
        """The same streamlines at 1 m/s."""
        return dataclasses.replace(self, speed=1.0)

    # -- limit cycle: the base's streamline, travelled at v ------------------------------------------------------
    @property
    def cycle_length(self) -> float:
        """Length [m] of the base's limit cycle (Loiter: 2π·radius exactly; otherwise ∫|Ψ|dt over one base
        period along its float RK4 cycle, Simpson's rule). Float, not proven:
        it only sets horizons (viable set, cycle check), whose proofs do not depend on its accuracy.
        Raises :class:`~followset.cycles.NoKnownCycleError` when the base has no known cycle."""
        return _cycle_length(self.base)

    @property
    def period(self) -> float:
        """Period [s] of the limit cycle travelled at v: :attr:`cycle_length` / v. Like a SympyField (which has
        no ``period``), a ConstantSpeed of a base without a known cycle raises AttributeError here, so that
        ``getattr(field, "period", default)`` takes the default."""
        from .cycles import has_known_cycle
        if not has_known_cycle(self.base):
            raise AttributeError(f"ConstantSpeed: no period: the base field type {type(self.base).__name__} has "
                                 f"no known limit cycle (known: Loiter, VanDerPol)")
        return self.cycle_length / self.speed

    def rotation_center(self) -> tuple[float, float] | None:
        """The base's: v·Ψ/|Ψ| is equivariant wherever Ψ is (|R·Ψ| = |Ψ|)."""
        return self.base.rotation_center()

    def cycle_point(self) -> np.ndarray | None:
        """The base's cycle point (same streamlines, so the same cycle), or None."""
        return self.base.cycle_point()

    def limit_cycle(self, n_periods: float = 1.0, dt: float | None = None) -> np.ndarray:
        """Points (K, 2) of the cycle over ``n_periods`` periods of Ψ_v, every ``dt`` seconds (default
        period/400): float RK4 of ẏ = Ψ_v from :meth:`cycle_point` (the cycle attracts, so the points stay
        on it up to the RK4 error). K = ceil(n_periods·period/dt) + 1, dt raised so that K ≤ 100 001.
        Raises NoKnownCycleError when the base has no known cycle."""
        from .cycles import MAX_STEPS, NoKnownCycleError
        from .model import rk4_step
        for name, val in (("n_periods", n_periods), ("dt", dt)):
            if val is None and name == "dt":
                continue
            if isinstance(val, (bool, np.bool_)) or not isinstance(val, (int, float, np.number)) \
                    or not (math.isfinite(val) and val > 0):
                raise ValueError(f"limit_cycle: parameter {name!r} must be a finite number > 0, got {_short(val)}")
        y = self.cycle_point()
        if y is None:
            raise NoKnownCycleError(f"no known limit cycle for the base field type {type(self.base).__name__} "
                                    f"of ConstantSpeed (known: Loiter, VanDerPol)")
        T = n_periods * self.period
        dt = self.period / 400.0 if dt is None else float(dt)
        dt = max(dt, T / MAX_STEPS)
        pts = [np.asarray(y, float)]
        for _ in range(int(math.ceil(T / dt))):
            pts.append(rk4_step(self, pts[-1], dt))
        return np.array(pts)


@functools.lru_cache(maxsize=32)
def _cycle_length(base: VectorField, n: int = 800) -> float:
    """[m] length of the base's limit cycle: 2π·radius for a Loiter; otherwise ∫_0^T |Ψ(y(t))| dt over one
    base period T by Simpson's rule on ``n`` (even) RK4 steps of the cycle (float; the error is dominated by
    the base period's own accuracy, e.g. 4e-4 relative for Van der Pol's series at mu = 1)."""
    if isinstance(base, Loiter):
        return 2 * math.pi * base.radius
    T = float(base.period)
    pts = base.limit_cycle(1.0, dt=T / n)[: n + 1]
    sp_ = np.hypot(*base(pts).T)
    if len(sp_) < n + 1:       # dt raised by the step budget: trapezoid on what there is
        return float(np.sum(0.5 * (sp_[1:] + sp_[:-1])) * T / n)
    w = np.ones(n + 1)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    return float(np.dot(w, sp_) * T / (3 * n))


_FORMULA_SYMBOLS = {"y1": Y1, "y2": Y2}


def _formula(name: str, v) -> sp.Expr:
    """SympyField's parameter ``name`` as a sympy expression in Y1, Y2.

    Text (from a file or a flag) goes through the parser only. A sympy expression
    built by Python code is printed and parsed back, which checks its symbols and
    functions the same way and guarantees its stored text is readable.
    """
    where = f"SympyField: parameter {name!r}"
    if isinstance(v, sp.Expr):
        free = sorted(str(s) for s in v.free_symbols if str(s) not in _FORMULA_SYMBOLS)
        if free:
            raise FormulaError(f"{where} has unknown symbols {free}; only y1, y2 are allowed")
        v = str(v)
    elif isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        if abs(int(v)) >= 10**MAX_DIGITS:       # (str() of a huge int raises, and the parser refuses it)
            raise FormulaError(f"{where}: number with more than {MAX_DIGITS} digits")
        v = str(int(v))
    elif isinstance(v, (float, np.floating)):
        v = repr(float(v))                      # 'inf' and 'nan' are then refused by the parser
    elif not isinstance(v, str):
        # anything else (dict, list, None, ...) is refused: sympify would have converted containers
        # element by element, evaluating strings inside them
        raise FormulaError(f"{where} must be a formula string, got {type(v).__name__}")
    return parse_formula(v, _FORMULA_SYMBOLS, where=where)


_FIELD_TYPES = {"VanDerPol": VanDerPol, "Loiter": Loiter, "SympyField": SympyField}


def field_from_dict(d: Mapping, _nested: bool = False) -> VectorField:
    """Inverse of :meth:`VectorField.to_dict`; errors name the bad key.

    ``{"type": "ConstantSpeed", "speed": v, "base": {...}}`` is read strictly: exactly these keys, ``base``
    one of the other types (nesting depth 1: a ConstantSpeed inside a ConstantSpeed is refused).
    """
    if not isinstance(d, Mapping) or "type" not in d:
        raise ValueError(f"field: expected a mapping with a 'type' key, got {_short(d)}")
    kind = d["type"]
    if kind == "ConstantSpeed":
        if _nested:
            raise ValueError("field ConstantSpeed: parameter 'base' must not be a ConstantSpeed (nesting depth 1)")
        unknown = set(d) - {"type", "speed", "base"}
        if unknown:
            raise ValueError(f"field ConstantSpeed: unknown parameter(s) {sorted(map(str, unknown))}; "
                             f"known: ['base', 'speed']")
        for k in ("speed", "base"):
            if k not in d:
                raise ValueError(f"field ConstantSpeed: missing parameter {k!r}")
        return ConstantSpeed(field_from_dict(d["base"], _nested=True), d["speed"])
    cls = _FIELD_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ValueError(f"field: unknown type {_short(kind)}; known: {sorted(_FIELD_TYPES)}")
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {k: v for k, v in d.items() if k != "type"}
    unknown = set(kwargs) - names
    if unknown:
        raise ValueError(f"field {kind}: unknown parameter(s) {sorted(map(str, unknown))}; "
                         f"known: {sorted(names)}")
    for k, v in kwargs.items():
        if isinstance(v, list):
            kwargs[k] = tuple(v)
    return cls(**kwargs)
