"""Fixtures of the `tokenbench run` tests (helpers live in runhelpers.py)."""

import pytest
from runhelpers import FAKE, FAKE_KNOBS


@pytest.fixture
def fake(monkeypatch):
    """Select the test-double evaluator for in-process CLI calls (and the workers they start)."""
    monkeypatch.setenv("TOKENBENCH_TEST_EVALUATOR", FAKE)
    for knob in FAKE_KNOBS:
        monkeypatch.delenv(knob, raising=False)
    return monkeypatch


@pytest.fixture(scope="session")
def ray_instance():
    """One local Ray instance (2 CPUs) for every Ray test of the session, started and stopped here."""
    ray = pytest.importorskip("ray", reason="the optional ray extra is not installed")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    yield ray
    ray.shutdown()
