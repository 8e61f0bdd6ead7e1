"""Field formulas are parsed, never evaluated (issue #10, item 1).

A formula from a map file, a certificate or paving manifest, or ``--field`` used
to reach ``sympy.sympify``, which evaluates Python: a field such as
``__import__('os').system(...) or y2`` ran the command. These tests feed such
text through every route and check that it is refused with a
:class:`FormulaError` naming the offending token, that nothing runs (a marker
file does not appear; sympy's string parser is never called), and that benign
formulas still mean exactly what they meant.
"""

from __future__ import annotations

import json
import re
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from followset.fields import SympyField, VanDerPol, Y1, Y2, field_from_dict
from followset.formula import (FUNCTIONS, MAX_DEPTH, MAX_DIGITS, MAX_EXPONENT, MAX_LENGTH, MAX_NODES,
                               FormulaError, parse_formula)

LOC = {"y1": Y1, "y2": Y2}
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@contextmanager
def no_text_evaluation():
    """sympy's only road from text to code is parse_expr -> eval_expr: make it fail loudly."""
    def boom(*args, **kwargs):
        raise AssertionError(f"sympy parsed text as Python: {args[:1]!r}")
    with mock.patch("sympy.parsing.sympy_parser.parse_expr", boom), \
            mock.patch("sympy.parsing.sympy_parser.eval_expr", boom):
        yield


def payload(marker) -> str:
    """A formula that, evaluated as Python, creates ``marker`` and still is a valid field (y2)."""
    return f"__import__('os').system('touch {marker}') or y2"


# ------------------------------------------------------------- hostile text
HOSTILE = [
    ("y1.__class__", r"unexpected character '\.' \(U\+002E\) at column 3"),
    ("__class__", r"unexpected name '__class__' at column 1; allowed names: y1, y2"),
    ("y1 + __builtins__", r"unexpected name '__builtins__' at column 6"),
    ("__import__('os').system('touch x') or y2", r"unexpected name '__import__' at column 1"),
    ("lambda: y1", r"unexpected name 'lambda' at column 1"),
    ("(lambda x: x)(y1)", r"unexpected name 'lambda' at column 2"),
    ("eval('y1')", r"unexpected name 'eval' at column 1"),
    ("exec('1')", r"unexpected name 'exec' at column 1"),
    ("open('/etc/passwd')", r"unexpected name 'open' at column 1"),
    ("tan(y1)", r"unexpected name 'tan' at column 1; .*functions: sin, cos, exp, sqrt"),
    ("Symbol('a')", r"unexpected name 'Symbol' at column 1"),
    ("y1[0]", r"unexpected character '\[' \(U\+005B\) at column 3"),
    ("y1 + 'a'", r"unexpected character \"'\" \(U\+0027\) at column 6"),
    ('"y1"', r"unexpected character '\"' \(U\+0022\) at column 1"),
    ("y1; y2", r"unexpected character ';' \(U\+003B\) at column 3"),
    ("sin(y1, y2)", r"unexpected character ',' \(U\+002C\) at column 7"),
    ("y1 if y2 else 0", r"unexpected name 'if' at column 4"),
    ("y1 y2", r"unexpected name 'y2' at column 4"),
    ("2y1", r"unexpected name 'y1' at column 2"),
    ("sin y1", r"expected '\(' after function 'sin' at column 5"),
    ("y1(2)", r"unexpected '\(' at column 3"),
    ("(y1", r"missing '\)' for the '\(' at column 1"),
    ("y1)", r"unexpected '\)' at column 3"),
    ("y1 +", r"unexpected end of formula at column 5"),
    ("ｙ1", r"unexpected character 'ｙ' \(U\+FF59\) at column 1"),          # fullwidth y
    ("у1 + y2", r"unexpected character 'у' \(U\+0443\) at column 1"),       # Cyrillic u
    ("y1 − y2", r"unexpected character '−' \(U\+2212\) at column 4"),       # minus sign
    ("y1 + ２", r"unexpected character '２' \(U\+FF12\) at column 6"),       # fullwidth digit
    ("", r"empty formula"),
    ("  \t", r"empty formula"),
    ("nan", r"unexpected name 'nan' at column 1"),
    ("NaN*y1", r"unexpected name 'NaN' at column 1"),
    ("inf", r"unexpected name 'inf' at column 1"),
    ("-oo + y1", r"unexpected name 'oo' at column 2"),
    ("zoo", r"unexpected name 'zoo' at column 1"),
    ("I*y1", r"unexpected name 'I' at column 1"),
    ("1/0", r"division by zero at column 2"),
    ("y1/(y2 - y2)", r"division by zero at column 3"),
    ("0**-1", r"division by zero at column 2"),
    ("sqrt(-4)", r"square root of a negative number at column 1"),
    ("(-1)^(1/2)", r"square root of a negative number at column 5"),
    ("y1^y2", r"exponent at column 3 must be a constant integer or half-integer"),
    ("y1^(1/3)", r"exponent at column 3 must be a constant integer or half-integer"),
    ("y1^1000000", rf"exponent 1000000 at column 3 is larger than {MAX_EXPONENT}"),
    ("9^9^9^9", r"exponent 387420489 at column 4 is larger than"),
    ("y1**-33", r"exponent -33 at column 3 is larger than"),
    ("(y1^16)^16", r"simplifies to 'y1\*\*256', which is refused: exponent 256"),
    ("((10^16)^16)^16", rf"number with more than {MAX_DIGITS} digits at column 9"),
    ("1e999999999", r"number '1e999999999' at column 1 has too many digits"),
    ("1e-300 * y1", r"number '1e-300' at column 1 has too many digits"),
    ("1" * (MAX_DIGITS + 1), r"has too many digits"),
    ("(" * (MAX_DEPTH + 10) + "y1" + ")" * (MAX_DEPTH + 10), rf"nested deeper than {MAX_DEPTH} levels at "
                                                               rf"column {MAX_DEPTH + 1}"),
    ("-" * (MAX_DEPTH + 1) + "y1", rf"nested deeper than {MAX_DEPTH} levels"),
    ("(" * 10_000 + "y1" + ")" * 10_000, rf"text is 20002 characters long, more than {MAX_LENGTH}"),
    ("y1 " * 1000, rf"more than {MAX_LENGTH}"),
    ("+".join(["1"] * (MAX_NODES // 2 + 1)), rf"more than {MAX_NODES} tokens"),
]


@pytest.mark.parametrize("text, message", HOSTILE, ids=[repr(t[:30]) for t, _ in HOSTILE])
def test_hostile_formula_is_refused_naming_the_token(text, message):
    with no_text_evaluation(), pytest.raises(FormulaError, match=message):
        parse_formula(text, where="psi1")


def test_error_names_the_parameter_and_is_a_value_error():
    with pytest.raises(ValueError, match=r"^psi1: unexpected name '__import__' at column 1; allowed names: "
                                         r"y1, y2, pi, E; functions: sin, cos, exp, sqrt, Abs, abs$"):
        parse_formula("__import__('os')", where="psi1")
    with pytest.raises(FormulaError, match=r"^SympyField: parameter 'psi2': unexpected name 'exec'"):
        SympyField("y2", "exec('1')")


def test_very_long_token_is_cut_in_the_message():
    with pytest.raises(FormulaError) as info:
        parse_formula("a" * 1500)
    assert len(str(info.value)) < 300


# --------------------------------------------------- every route, nothing runs
def test_sympyfield_does_not_run_code(tmp_path):
    marker = tmp_path / "MARKER"
    with no_text_evaluation(), pytest.raises(FormulaError, match="'__import__' at column 1"):
        SympyField(payload(marker), "-y1")
    assert not marker.exists()


def test_field_from_dict_does_not_run_code(tmp_path):
    marker = tmp_path / "MARKER"
    with no_text_evaluation(), pytest.raises(FormulaError, match="'__import__'"):
        field_from_dict({"type": "SympyField", "psi1": "y2", "psi2": payload(marker)})
    assert not marker.exists()


@pytest.mark.parametrize("value", [{"a": "PAYLOAD"}, ["PAYLOAD"], ("PAYLOAD", "y1"), None, True, {"PAYLOAD"}])
def test_non_string_formula_is_refused_unconverted(tmp_path, value):
    """sympify converts containers element by element, evaluating the strings inside them."""
    marker = tmp_path / "MARKER"

    def fill(v):
        if isinstance(v, str):
            return payload(marker)
        if isinstance(v, dict):
            return {k: fill(x) for k, x in v.items()}
        if isinstance(v, (list, tuple, set)):
            return type(v)(fill(x) for x in v)
        return v
    with no_text_evaluation(), pytest.raises(FormulaError, match=r"parameter 'psi1' must be a formula string"):
        field_from_dict({"type": "SympyField", "psi1": fill(value), "psi2": "-y1"})
    assert not marker.exists()


def _map_with_field(tmp_path, field) -> Path:
    from followset.mapspec import MAPS_DIR
    d = json.loads((MAPS_DIR / "paper.json").read_text())
    d["field"] = field
    path = tmp_path / "hostile.json"
    path.write_text(json.dumps(d))
    return path


def test_map_file_does_not_run_code(tmp_path):
    from followset.mapspec import MapSpecError, load_map
    marker = tmp_path / "MARKER"
    path = _map_with_field(tmp_path, {"type": "SympyField", "psi1": payload(marker), "psi2": "-y1"})
    with no_text_evaluation(), pytest.raises(MapSpecError, match=r"hostile\.json.*field: .*psi1.*'__import__'"):
        load_map(path)
    assert not marker.exists()


def test_map_file_with_benign_formula_loads(tmp_path):
    from followset.mapspec import load_map
    path = _map_with_field(tmp_path, {"type": "SympyField", "psi1": "y2", "psi2": "-(0.01*y1^2 - 1)*y2 - y1",
                                      "speed": 0.05})
    with no_text_evaluation():
        spec = load_map(path)
    assert spec.field == SympyField("y2", "-y1 + y2*(1 - y1**2/100)", speed=0.05)


def test_cli_field_option_does_not_run_code(tmp_path, capsys):
    from followset.cli import main
    marker = tmp_path / "MARKER"
    field = json.dumps({"type": "SympyField", "psi1": payload(marker), "psi2": "-y1"})
    with no_text_evaluation(), pytest.raises(SystemExit) as info:
        main(["pave", "paper", "--field", field, "--out", str(tmp_path / "p")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--field" in err and "'__import__' at column 1" in err
    assert not marker.exists()


def test_paving_file_does_not_run_code(tmp_path):
    from followset.paving import Paving
    marker = tmp_path / "MARKER"
    empty = np.zeros((0, 2, 2))
    boxes = np.array([[[-1.0, 0.0], [-1.0, 0.0]]])
    path = Paving(box=np.array([[-1.0, 1.0], [-1.0, 1.0]]), eps=0.5, inside=boxes, undecided=empty,
                  outside=empty, field=SympyField("y2", "-y1")).save(tmp_path / "p.npz")
    assert Paving.load(path).field == SympyField("y2", "-y1")          # the untouched file is fine
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    man = json.loads(bytes(arrays.pop("manifest")).decode())
    man["field"]["psi1"] = payload(marker)                             # arrays (and their hash) unchanged
    with open(path, "wb") as fh:
        np.savez_compressed(fh, manifest=np.frombuffer(json.dumps(man, sort_keys=True).encode(), np.uint8),
                            **arrays)
    with no_text_evaluation(), pytest.raises(ValueError, match="'__import__'"):
        Paving.load(path)
    assert not marker.exists()


# ------------------------------------------------------ benign formulas unchanged
BENIGN = [
    "y2", "-y1", "0", "-(0.01*y1**2 - 1)*y2 - y1", "-(0.01*y1^2 - 1)*y2 - y1",
    "-y2 + y1*(1 - (y1**2 + y2**2)/25)", "y1 + y2*(1 - (y1**2 + y2**2)/25)",
    "y2 + 0.1*sin(y1)", "-y1 + exp(-y2**2/50)*y2", "-y1 + y2**3/100", "sqrt(y1**2 + 1)", "exp(-y1)",
    "1/100", "1e-3*y1 + 2.5E2*y2", ".5*y1 - 3.*y2", "2**-1*y1", "2**3**2", "-2**2*y1", "-y1**2",
    "+y1 - -y2", "y1/y2/3", "y1**(3/2)", "1/sqrt(y1**2 + y2**2 + 1)", "cos(pi*y1/2)", "abs(y1) + Abs(y2)",
    "exp(1)*y1", "E*y2", "sqrt(2)*y1", "(y1 - 1)*(y2 + 1)**2", "y1^-2", "sin(y1)**2 + cos(y1)**2",
    "  y1\t+\ny2  ",
]


@pytest.mark.parametrize("text", BENIGN)
def test_benign_formula_equals_sympify(text):
    expected = sp.sympify(text, rational=True, locals=LOC)
    with no_text_evaluation():
        got = parse_formula(text)
    assert got == expected
    assert parse_formula(str(got)) == got


def test_decimals_are_exact_rationals():
    assert parse_formula("0.01") == sp.Rational(1, 100)
    assert parse_formula("1.5e-3") == sp.Rational(3, 2000)
    assert parse_formula("2E+2") == sp.Integer(200)
    assert parse_formula("0.1").is_Rational


def test_custom_symbols():
    a = sp.Symbol("speed", positive=True)
    assert parse_formula("speed*y1", {"y1": Y1, "speed": a}) == a * Y1
    with pytest.raises(FormulaError, match="unexpected name 'y2'.*allowed names: y1, speed"):
        parse_formula("y2", {"y1": Y1, "speed": a})
    with pytest.raises(ValueError, match="parameter 'symbols': 'sin' is not a usable variable name"):
        parse_formula("y1", {"sin": sp.Symbol("sin")})
    with pytest.raises(ValueError, match="parameter 'symbols': 'v' must map to a sympy Symbol named 'v'"):
        parse_formula("v", {"v": Y1})


@pytest.mark.parametrize("psi1, psi2", [("y2", "-(0.01*y1**2 - 1)*y2 - y1"),
                                        ("-y2 + y1*(1 - (y1**2 + y2**2)/25)", "y1 + y2*(1 - (y1**2 + y2**2)/25)"),
                                        ("y2 + 0.1*sin(y1)", "-y1 + exp(-y2**2/50)*y2")])
def test_sympyfield_stores_what_it_stored_before(psi1, psi2):
    """SympyField stored str(sympify(text, rational=True)): same text, so map and certificate hashes hold."""
    with no_text_evaluation():
        f = SympyField(psi1, psi2)
        d = f.to_dict()
        again = field_from_dict(d)
    assert d["psi1"] == str(sp.sympify(psi1, rational=True, locals=LOC))
    assert d["psi2"] == str(sp.sympify(psi2, rational=True, locals=LOC))
    assert again == f
    np.testing.assert_allclose(again(np.array([0.3, -0.7])), f(np.array([0.3, -0.7])))


def test_every_whitelisted_function_compiles_in_every_backend():
    from followset.symbolic import compile_float, compile_interval
    from followset.tape import compile_tape
    for name in FUNCTIONS:
        e = parse_formula(f"{name}(y1 + 2) * y2")
        compile_float([e], (Y1, Y2))
        compile_interval([e], (Y1, Y2))
        compile_tape([e], (Y1, Y2))


def test_field_whose_derivatives_do_not_compile_is_refused_at_construction():
    """Abs(y1) compiles, but its derivative sign(y1) (needed by the controller's JΨ) does not."""
    with pytest.raises(FormulaError, match=r"derivatives .* use DiracDelta, sign, which cannot be compiled"):
        SympyField("Abs(y1) + y2", "-y1")


# ----------------------------------------------------- programmatic expressions
def test_sympy_expression_from_python_is_checked_and_stored_as_readable_text():
    f = SympyField(sp.Symbol("y2"), -sp.Symbol("y1") / 10)
    assert (f.psi1, f.psi2) == ("y2", "-y1/10")
    assert parse_formula(f.psi2) == -Y1 / 10
    with pytest.raises(FormulaError, match=r"parameter 'psi1' has unknown symbols \['a'\]"):
        SympyField(sp.Symbol("a") * Y1, "-y1")
    with pytest.raises(FormulaError, match=r"parameter 'psi1' has unknown symbols \['pi'\]"):
        SympyField(sp.Symbol("pi") * Y1, "-y1")        # a symbol, not the constant
    with pytest.raises(FormulaError, match=r"parameter 'psi1': unexpected name 'tan'"):
        SympyField(sp.tan(Y1), "-y1")
    with pytest.raises(FormulaError, match=r"parameter 'psi1': exponent 40 .* larger than"):
        SympyField(Y1**40, "-y1")


def test_numbers_as_formulas():
    assert SympyField("y2", 0).psi2 == "0"
    assert SympyField("y2", 0.25).psi2 == "1/4"
    with pytest.raises(FormulaError, match=r"parameter 'psi2': unexpected name 'nan'"):
        SympyField("y2", float("nan"))
    with pytest.raises(FormulaError, match=r"parameter 'psi2': number with more than"):
        SympyField("y2", 10**5000)


# ------------------------------------------- other hostile values of the fields
@pytest.mark.parametrize("kwargs, message", [
    ({"type": "SympyField", "speed": "1"}, r"SympyField: parameter 'speed' must be a number, got '1'"),
    ({"type": "SympyField", "speed": [1, 2]}, r"SympyField: parameter 'speed' must be a number"),
    ({"type": "VanDerPol", "mu": {"a": 1}}, r"VanDerPol: parameter 'mu' must be a number"),
    ({"type": "VanDerPol", "center": "ab"}, r"VanDerPol: parameter 'center' must be 2 finite coordinates"),
    ({"type": "VanDerPol", "center": [1, 2, 3]}, r"VanDerPol: parameter 'center' must be 2 finite"),
    ({"type": "Loiter", "center": 5}, r"Loiter: parameter 'center' must be 2 finite coordinates"),
    ({"type": "Loiter", "radius": None}, r"Loiter: parameter 'radius' must be"),
    ({"type": ["VanDerPol"]}, r"field: unknown type \['VanDerPol'\]"),
])
def test_field_parameters_of_the_wrong_type_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        field_from_dict(kwargs)


def test_valid_fields_unchanged():
    assert VanDerPol(center=[1, 2]).center == (1.0, 2.0)
    assert field_from_dict(VanDerPol(mu=2.0, center=(1.0, -2.0)).to_dict()) == VanDerPol(mu=2.0, center=(1.0, -2.0))


# ------------------------------------------------------------ hypothesis
_LEAVES = st.one_of(
    st.sampled_from([Y1, Y2, sp.pi]),
    st.integers(-6, 6).map(sp.Integer),
    st.builds(sp.Rational, st.integers(-9, 9), st.integers(1, 9)),
)


def _extend(children):
    binary = st.tuples(st.sampled_from(["+", "-", "*", "/"]), children, children)
    power = st.tuples(st.just("^"), children, st.sampled_from([-3, -2, -1, 2, 3, sp.Rational(1, 2),
                                                               sp.Rational(3, 2), sp.Rational(-1, 2)]))
    func = st.tuples(st.sampled_from(sorted(FUNCTIONS)), children)
    return st.one_of(binary, power, func).map(_build)


def _build(t):
    """A sympy tree from (op, ...) built by Python code (not text); zoo/nan/I may appear and are expected."""
    if t[0] in FUNCTIONS:
        return FUNCTIONS[t[0]](t[1])
    op, a, b = t
    return {"+": lambda: a + b, "-": lambda: a - b, "*": lambda: a * b, "/": lambda: a / b,
            "^": lambda: a ** b}[op]()


EXPRS = st.recursive(_LEAVES, _extend, max_leaves=10)


def _representable(e: sp.Expr) -> bool:
    """True if e is a finite real expression within the parser's limits."""
    if e.has(sp.zoo, sp.nan, sp.oo, -sp.oo, sp.I) or e.atoms(sp.AccumBounds):   # sin(oo) is AccumBounds(-1, 1)
        return False
    for p in e.atoms(sp.Pow):
        ex = p.exp
        if not ex.is_Rational or ex.q not in (1, 2) or abs(ex.p) > MAX_EXPONENT * ex.q:
            return False
        if (ex.is_negative and p.base.is_zero) or (ex.q == 2 and p.base.is_number and p.base.is_negative):
            return False
    if any(abs(r.p) >= 10**MAX_DIGITS or r.q >= 10**MAX_DIGITS for r in e.atoms(sp.Rational)):
        return False
    if {type(f).__name__ for f in e.atoms(sp.Function)} - set(FUNCTIONS):
        return False
    return len(str(e)) <= MAX_LENGTH


@FUZZ
@given(EXPRS)
@example(sp.sin(sp.oo))           # AccumBounds(-1, 1): not a formula (found by CI's hypothesis run)
def test_round_trip_of_sympy_trees(e):
    """Random expression trees -> str (what SympyField and the manifests store) -> parse -> the same tree."""
    if not _representable(e):
        with no_text_evaluation(), pytest.raises(FormulaError):
            parse_formula(str(e))
        return
    with no_text_evaluation():
        got = parse_formula(str(e))
        assert parse_formula(str(got)) == got            # what is stored reads back exactly
    assert got in _sympy_readings(str(e))
    if sp.sympify(str(e), rational=True, locals=LOC) == e:   # sympy reads its own output back
        assert got == e


def test_tree_outside_sympys_normal_form_reads_back_as_its_printed_form():
    """sympify gives 1/(y1**2*Abs(Abs(y1))) here, whose text reads back as 1/(y1**2*Abs(y1))."""
    got = parse_formula("Abs(Abs(y1**-3))")
    assert got == 1 / (Y1**2 * sp.Abs(Y1))
    assert parse_formula(str(got)) == got


def _sympy_readings(text: str) -> tuple[sp.Expr, sp.Expr]:
    """sympify's tree of (our own, benign) ``text``, and of that tree's printed form: the parser returns
    the first, or the second for the rare tree sympy prints outside its normal form (Abs(Abs(y1**-3)))."""
    ref = sp.sympify(text, rational=True, locals=LOC)
    return ref, sp.sympify(str(ref), rational=True, locals=LOC)


_NUMBERS = st.one_of(st.integers(0, 10**6).map(str),
                     st.builds(lambda a, b: f"{a}.{b}", st.integers(0, 999), st.integers(0, 999)),
                     st.builds(lambda a, e: f"{a}e{e}", st.integers(1, 99), st.integers(-5, 5)))
_ATOMS = st.one_of(_NUMBERS, st.sampled_from(["y1", "y2", "pi", "E"]))


def _text_extend(children):
    return st.one_of(
        st.builds(lambda a, op, b: f"{a} {op} {b}", children, st.sampled_from(["+", "-", "*", "/"]), children),
        st.builds(lambda a, op, n: f"({a}){op}{n}", children, st.sampled_from(["**", "^"]),
                  st.sampled_from(["2", "3", "-1", "(1/2)", "(-3/2)"])),
        st.builds(lambda s, a: f"{s}{a}", st.sampled_from(["-", "+"]), children),
        st.builds(lambda f, a: f"{f}({a})", st.sampled_from(sorted(FUNCTIONS)), children),
        children.map(lambda a: f"({a})"),
    )


@FUZZ
@given(st.recursive(_ATOMS, _text_extend, max_leaves=12))
def test_grammar_formulas_mean_what_sympify_says(text):
    """For formulas of the grammar, the parse equals sympify's (benign text: evaluating it is harmless)."""
    try:
        with no_text_evaluation():
            got = parse_formula(text)
    except FormulaError as exc:      # a refusal names why: one of the documented checks
        assert re.search(r"division by zero|square root of a negative|exponent|digits|simplifies", str(exc))
        return
    assert got in _sympy_readings(text)
    assert parse_formula(str(got)) == got


_SOUP = st.sampled_from([
    "y1", "y2", "sin", "exp", "sqrt", "Abs", "pi", "E", "1", "0", "2.5", "1e9", "9", "(", ")", "+", "-", "*", "/",
    "**", "^", ".", ",", ";", ":", "'", '"', "[", "]", "{", "}", "=", "==", "lambda", "__import__", "os", "system",
    "__class__", "__globals__", "eval", "exec", "open", "touch", "import", "\\", "#", "@", "`", "$", "\n", " ",
    "ｙ", "²", "−", "∞", "nan", "inf", "oo", "zoo", "I",
])


def _parse_or_refuse(text: str):
    try:
        e = parse_formula(text)
    except FormulaError:
        return None
    assert isinstance(e, sp.Expr)
    return e


@FUZZ
@given(st.text(max_size=80))
def test_fuzz_random_text(text):
    with no_text_evaluation():
        _parse_or_refuse(text)


@FUZZ
@given(st.lists(_SOUP, max_size=30), st.sampled_from(["", " "]))
def test_fuzz_token_soup(tokens, sep):
    with no_text_evaluation():
        e = _parse_or_refuse(sep.join(tokens))
    if e is not None:
        assert parse_formula(str(e)) == e


@pytest.mark.parametrize("d, name", [
    ({"type": "VanDerPol", "mu": True}, "mu"),
    ({"type": "Loiter", "speed": False}, "speed"),
    ({"type": "Loiter", "clockwise": 1}, "clockwise"),
    ({"type": "Loiter", "center": [True, 0.0]}, "center"),
])
def test_field_classes_refuse_booleans_and_non_boolean_flags(d, name):
    """The field classes themselves refuse what the map loader refuses, so fields read from certificate
    or paving manifests (no map loader on that path) get the same checks."""
    from followset.fields import field_from_dict
    with pytest.raises(ValueError, match=name):
        field_from_dict(d)
