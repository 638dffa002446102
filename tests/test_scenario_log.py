"""tests/scenario_log.py: a failed scenario fails its test with the line that failed first.

The Blender sessions record through ScenarioLog in another process; here the same recorder
runs scenarios in this one (no Blender needed), and ``checked`` reads the records back.
"""

from __future__ import annotations

import inspect
import json

import pytest
from scenario_log import ScenarioLog, Scenarios, checked


def _lookup(table):
    return table["missing"]


def _failing_helper_scenario():
    return {"value": _lookup({})}


def _failing_library_scenario():
    return json.loads("{not json")


def _line_of(function, text: str) -> int:
    lines, first = inspect.getsourcelines(function)
    return first + next(i for i, line in enumerate(lines) if text in line)


@pytest.fixture
def records(tmp_path):
    log = ScenarioLog(tmp_path / "results.json", blender="none")
    log("passes")(lambda: {"value": 1})
    log("helper_fails")(_failing_helper_scenario)
    log("library_fails")(_failing_library_scenario)
    results = json.loads((tmp_path / "results.json").read_text())
    results["_process"] = {"returncode": 0, "stderr": ""}
    return results


def _failure(results, name) -> list[str]:
    with pytest.raises(AssertionError) as caught:
        checked(results, name, label="Blender 9.9: ")
    return str(caught.value).splitlines()


def test_a_passing_scenario_gives_its_record(records):
    assert checked(records, "passes")["value"] == 1


def test_the_first_line_names_the_innermost_failing_line_of_the_scenario_file(records):
    lines = _failure(records, "helper_fails")
    line = _line_of(_lookup, 'table["missing"]')
    assert lines[0] == f"Blender 9.9: scenario 'helper_fails' failed at {__file__}:{line}, in _lookup"
    assert lines[1].strip() == 'return table["missing"]' and lines[2] == "KeyError: 'missing'"
    assert "Blender-side traceback:" in lines and lines[-1] == "KeyError: 'missing'"  # the whole traceback follows


def test_an_error_raised_in_a_library_names_the_scenario_line_then_where_it_was_raised(records):
    lines = _failure(records, "library_fails")
    line = _line_of(_failing_library_scenario, "json.loads")
    assert lines[0].endswith(f"failed at {__file__}:{line}, in _failing_library_scenario")
    assert lines[2].startswith("JSONDecodeError:")
    assert lines[3].startswith("raised at ") and "json" in lines[3]


def test_a_scenario_that_did_not_run_says_so_with_the_process(records):
    with pytest.raises(AssertionError, match="scenario 'never' did not run: {'returncode': 0"):
        checked(records, "never")


def test_scenarios_register_in_the_order_they_are_written():
    scenario = Scenarios()

    @scenario("second")
    def b():
        return {}

    @scenario("first")
    def a():
        return {}

    assert list(scenario.items()) == [("second", b), ("first", a)]
