"""``opeb envs check``: the built-in tasks and the Gymnasium adapter pass, broken ones fail."""

from __future__ import annotations

from pathlib import Path

import pytest

import environments
from environments import get_environment, names
from environments.check import check_environment
from opeb_cli.app import app

PLUGIN_DIR = Path(__file__).parent / "plugin_pkg"
MOUNTAIN_CAR = "gym:MountainCarContinuous-v0?n=60&skill_dim=2&action_noise=0.1"


@pytest.fixture(autouse=True)
def plugin(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    environments._build.cache_clear()
    yield
    environments._build.cache_clear()


def failed(findings) -> dict[str, str]:
    return {finding.check: finding.detail for finding in findings if finding.passed is False}


@pytest.mark.parametrize("name", names())
def test_every_built_in_environment_passes(name: str) -> None:
    findings = check_environment(get_environment(name), jit=name == "four-rooms")
    assert failed(findings) == {}
    assert all(finding.passed for finding in findings)


def test_the_gymnasium_adapter_and_a_plugin_pass() -> None:
    pytest.importorskip("gymnasium")
    for spec in (MOUNTAIN_CAR, "toy-line?n=4"):
        findings = check_environment(get_environment(spec), jit=False)
        assert failed(findings) == {}, spec
        assert len(findings) == 7


@pytest.mark.parametrize(
    ("kind", "check", "message"),
    [
        ("random", "same noise, same s_n", "draws randomness of its own"),
        ("nan", "finite outputs", "10x beyond the bounds gave NaN or infinity"),
        ("shape", "shapes and dtypes", "s_n has shape [16, 2], expected [16, 1]"),
    ],
)
def test_a_broken_environment_fails_the_check_it_breaks(kind: str, check: str, message: str):
    problems = failed(check_environment(get_environment(f"toy-broken?kind={kind}"), jit=False))
    assert list(problems) == [check]
    assert message in problems[check]


def test_an_environment_that_accepts_nan_actions_fails() -> None:
    good = get_environment("toy-line")

    class Lenient(type(good)):
        def validate_actions(self, a):
            return a

    lenient = Lenient(**good.__dict__)
    assert failed(check_environment(lenient, jit=False)) == {
        "NaN actions": "validate_actions accepted an action holding NaN"
    }


def test_cli_passes_a_good_environment_and_fails_a_broken_one(runner, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    good = runner.invoke(app, ["envs", "check", "toy-line"])
    assert good.exit_code == 0, good.output
    assert "toy-line: all 8 checks passed" in good.output
    broken = runner.invoke(app, ["envs", "check", "toy-broken?kind=random"])
    assert broken.exit_code == 1
    assert "FAIL" in broken.output
    assert "2 of 8 checks failed; first: same noise, same s_n: the same actions" in broken.output
    unknown = runner.invoke(app, ["envs", "check", "no-such-env"])
    assert unknown.exit_code == 2
    assert unknown.output.startswith("error: unknown environment 'no-such-env'")
