"""controller/registry.py: names, factory checks and the design delay option."""

from __future__ import annotations

import pytest

from controller.daemon.worker.solver import controller_timing
from controller.registry import C_CONTROLLERS, CONTROLLERS, DELAY_DESIGNED, make_controller
from plant.params import load_params

PY_CONTROLLERS = sorted(set(CONTROLLERS) - set(C_CONTROLLERS))


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.mark.parametrize("name", PY_CONTROLLERS)
def test_delay_designed_are_exactly_the_controllers_designed_for_a_delay(params, name):
    """A Python controller that reports a design delay (settings.tau_c) is DELAY_DESIGNED and
    predicts over the tau_c it is given; every other one has none and ignores the option."""
    ctrl = make_controller(name, params)
    assert ("tau_c" in controller_timing(ctrl)) == (name in DELAY_DESIGNED)
    given = make_controller(name, params, tau_c=0.004)
    if name in DELAY_DESIGNED:
        assert controller_timing(given)["tau_c"] == 0.004
    else:
        assert controller_timing(given) == controller_timing(ctrl)


def test_the_generated_c_controllers_take_the_delay_option():
    """The generated C builds make_mpc's controller, so it takes 'tau_c' like mpc does."""
    assert set(C_CONTROLLERS) <= DELAY_DESIGNED


def test_an_unknown_name_lists_the_known_ones(params):
    with pytest.raises(ValueError, match="unknown controller 'nope'.*sh-add"):
        make_controller("nope", params)
