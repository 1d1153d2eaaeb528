"""Shared fixtures: the shipped configuration files, loaded once."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the project's own copies of shared/paper/law_vectors*.json: a fresh clone tests against them
SHARED_VECTORS = ROOT / "tests" / "data" / "law_vectors.json"
VECTORS_4DOF = ROOT / "tests" / "data" / "law_vectors_4dof.json"
PAPER_VEHICLE_4DOF = ROOT / "configs" / "vehicles" / "paper_rov_4dof.toml"
PAPER_CONTROLLER_4DOF = ROOT / "configs" / "controller.paper_4dof.toml"
PAPER_VEHICLE = ROOT / "configs" / "vehicles" / "paper_rov.toml"
BLUEROV2 = ROOT / "configs" / "vehicles" / "bluerov2_heavy.toml"
PAPER_CONTROLLER = ROOT / "configs" / "controller.paper.toml"
PHTRACK = [sys.executable, "-m", "clients.cli"]


def skip_unless_ci(reason: str) -> None:
    """Skip a test that needs a privilege or tool this machine lacks, except under CI=true: CI runs
    as root with every tool, so a skip there would let a broken test pass silently: fail instead."""
    import os

    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true, and this test cannot run: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def paper_vehicle():
    from service.config import load_vehicle

    return load_vehicle(PAPER_VEHICLE)


@pytest.fixture(scope="session")
def bluerov2():
    from service.config import load_vehicle

    return load_vehicle(BLUEROV2)


@pytest.fixture(scope="session")
def paper_controller():
    from service.config import load_controller

    return load_controller(PAPER_CONTROLLER)


@pytest.fixture(scope="session")
def paper_params(paper_vehicle, paper_controller):
    from service.law import make_params

    return make_params(paper_vehicle.model, paper_controller.gains)


@pytest.fixture(scope="session")
def paper4_vehicle():
    from service.config import load_vehicle

    return load_vehicle(PAPER_VEHICLE_4DOF)


@pytest.fixture(scope="session")
def paper4_controller():
    from service.config import load_controller

    return load_controller(PAPER_CONTROLLER_4DOF)


@pytest.fixture(scope="session")
def paper4_params(paper4_vehicle, paper4_controller):
    from service.law import make_params

    return make_params(paper4_vehicle.model, paper4_controller.gains)


# The fast tier (`pytest -m fast`, README): the tests of these modules, which start no process and open no bus,
# but for those marked slow. For the edit-test loop; CI runs everything.
PURE_MODULES = {
    "test_ardusub_map", "test_bus", "test_closed_loop", "test_config", "test_config_fuzz", "test_core", "test_core_4dof",
    "test_core_vehicle", "test_drag", "test_envelope", "test_law", "test_operator", "test_plant", "test_rc_map",
    "test_readme", "test_runaway", "test_sitl_vehicle",
}


def pytest_configure(config):
    config.addinivalue_line("markers", "fast: a pure test (no process, no bus) in the fast tier (pytest -m fast)")
    config.addinivalue_line("markers", "slow: a pure test too long for the fast tier (seconds to minutes)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__.rsplit(".", 1)[-1] in PURE_MODULES and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.fast)
