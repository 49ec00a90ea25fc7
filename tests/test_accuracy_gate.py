"""The accuracy gate's verdict (benchmarks/accuracy_gate.py): what fails it and what does not.

The gate itself runs in CI (.ci/run) on every sequence; here its comparison is checked on
made-up numbers, so that a change to the rule is a test failure, not a silent loosening.
"""

import importlib.util
from pathlib import Path

import pytest

GATE = Path(__file__).resolve().parents[1] / "benchmarks" / "accuracy_gate.py"


@pytest.fixture(scope="module")
def gate():
    spec = importlib.util.spec_from_file_location("accuracy_gate", GATE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def row(med=0.05, rms=0.1, hmed=2.0, hrms=5.0, usable=90, pairs=99, statuses=None, ate=0.01):
    return {"pairs": pairs, "omega_med": med, "omega_rms": rms, "heading_med": hmed, "heading_rms": hrms,
            "ate_path": ate, "usable": usable, "statuses": statuses or {"ok": usable, "uncertain": pairs - usable}}


def test_equal_or_better_passes(gate):
    baseline = {"sequences": {"a": row(), "b": row(hmed=None, hrms=None, ate=None)}}
    current = {"a": row(med=0.0525, rms=0.09, ate=0.0104), "b": row(hmed=None, hrms=None, usable=95, ate=None)}
    lines, failures = gate.compare(current, baseline, 0.05)
    assert failures == [] and len(lines) == 4


@pytest.mark.parametrize("key", ["omega_med", "omega_rms", "heading_med", "heading_rms", "ate_path"])
def test_a_statistic_growing_beyond_the_tolerance_fails(gate, key):
    baseline = {"sequences": {"a": row()}}
    grown = row()
    grown[key] *= 1.051
    _, failures = gate.compare({"a": grown}, baseline, 0.05)
    assert len(failures) == 1 and failures[0].startswith(f"a: {key}")


def test_fewer_usable_pairs_a_missing_sequence_or_statistic_fail(gate):
    baseline = {"sequences": {"a": row(), "b": row()}}
    _, failures = gate.compare({"a": row(usable=85)}, baseline, 0.05)
    assert any("usable" in f for f in failures) and any(f.startswith("b:") for f in failures)
    _, failures = gate.compare({"a": row(med=None), "b": row()}, baseline, 0.05)
    assert failures == ["a: omega_med is not measured any more (baseline 0.05)"]
