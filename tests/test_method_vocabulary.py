"""One method vocabulary: `pipeline/evaluation/methods.py` is the only module of pipeline/ and
stages/ that spells a method name or splits one; names parse and print back unchanged."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from pipeline.config import PredictParams
from pipeline.errors import ConfigError
from pipeline.evaluation.methods import SEPARATOR, Estimator, Form, MethodName, VariantName

REPO = Path(__file__).resolve().parents[1]
VOCABULARY = Path("pipeline/evaluation/methods.py")
# (file, literal) spelled outside the vocabulary on purpose, each with its reason
ALLOWED_LITERALS = {
    # predict.method's default, a params value like params.yaml's: parsed by MethodName.parse where it is read
    (Path("pipeline/config.py"), "multi_target:smoother"),
}
# colon splits that are not of method names
ALLOWED_SPLITS = {
    Path("stages/executors.py"),  # a Ray address, `ray://host:port`
    Path("stages/kernels.py"),  # a /proc/cpuinfo line, `vendor_id : GenuineIntel`
}
_WORD = re.compile(r"[A-Za-z0-9_]*")


def _is_method_name(literal: str) -> bool:
    """A whole string literal that spells a method name or a piece of one: a classical estimator
    (`"kalman"`), `<estimator>:<form>`, `:<form>` (in an f-string) or `<classical estimator>:`."""
    if literal in set(Estimator):
        return True
    head, separator, tail = literal.partition(SEPARATOR)
    if not separator or not _WORD.fullmatch(head):
        return False
    return tail in set(Form) or (tail == "" and head in set(Estimator))


def _findings(source: str) -> list[tuple[int, str | None]]:
    """(line, literal) of each method-name literal in `source`; (line, None) of each colon split."""
    found: list[tuple[int, str | None]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and _is_method_name(node.value):
            found.append((node.lineno, node.value))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr in ("split", "rsplit", "partition", "rpartition") and node.args
              and isinstance(node.args[0], ast.Constant) and node.args[0].value == SEPARATOR):
            found.append((node.lineno, None))
    return found


def test_no_module_but_the_vocabulary_spells_or_splits_a_method_name():
    offences = []
    for path in sorted([*REPO.glob("pipeline/**/*.py"), *REPO.glob("stages/**/*.py")]):
        relative = path.relative_to(REPO)
        if relative == VOCABULARY:
            continue
        for line, literal in _findings(path.read_text()):
            if (relative, literal) in ALLOWED_LITERALS or (literal is None and relative in ALLOWED_SPLITS):
                continue
            offences.append(f"{relative}:{line}: " + (repr(literal) if literal else f"a split on {SEPARATOR!r}"))
    assert not offences, f"method names outside {VOCABULARY} (build and read them with MethodName): {offences}"


@pytest.mark.parametrize("source", [
    'name = "kalman:tracker"', 'name = f"{variant}:smoother"', 'name = f"{KALMAN}:both"', 'if name == "constant": pass',
    'x = n.startswith("kalman:")', 'estimator = name.split(":")[0]', 'head, _, form = name.partition(":")',
    'name = "fusion_nll:both"', 'names = ("hold_last_cluster", "candidates")',
])
def test_the_scan_finds_a_method_name_however_it_is_spelled(source):
    assert _findings(source), source


@pytest.mark.parametrize("source", [
    'x = params.get("causal", False)', 'url = "ray://head:10001"', 'key = "tracker.gate_chi2"',
    'doc = "the `kalman:tracker` method is the filter"', 'x = f"{a}: {b}"', 'x = "smoother"', 'x = s.split(",")',
    'x = "reference_point"',
])
def test_the_scan_leaves_unrelated_strings_alone(source):
    assert not _findings(source), source


@pytest.mark.parametrize("name", ["constant", "hold_last_cluster", "kalman:tracker", "kalman:smoother", "kalman:both",
                                  "reference_only_radar:outlier_fix", "candidates:tracker", "fusion_nll:smoother",
                                  "fusion_nll_seed1:causal", "temporal_offline:gru", "fusion_paper:none"])
def test_a_name_parses_and_prints_back_unchanged(name):
    assert str(MethodName.parse(name)) == name


def test_parse_types_classical_estimators_and_trained_variants_apart():
    assert MethodName.parse("kalman:smoother") == MethodName(Estimator.kalman, Form.smoother)
    assert MethodName.parse("constant") == MethodName(Estimator.constant)
    variant = MethodName.parse("fusion_nll:both")
    assert variant == MethodName(VariantName("fusion_nll"), Form.outlier_fix_and_smoothing)
    assert not isinstance(variant.estimator, Estimator)


@pytest.mark.parametrize("name", ["", ":causal", "kalman:", "kalman:filter", "kalman:rts",  # kalman:rts: now :smoother
                                  "fusion_nll:smoother:causal"])
def test_a_malformed_name_is_a_config_error_naming_the_forms(name):
    with pytest.raises(ConfigError, match="smoother"):
        MethodName.parse(name)


def test_the_predict_default_is_a_method_name():
    assert str(MethodName.parse(PredictParams().method)) == PredictParams().method
