"""Parameter files load, and bad ones stop with an error naming the key."""

import copy

import pytest
import yaml

from plant.params import DEFAULT_PARAMS, UNLOADED_PARAMS, ParamsError, load_params
from plant.params.loader import load_yaml_file, params_from_dict


@pytest.fixture()
def raw() -> dict:
    return yaml.safe_load(DEFAULT_PARAMS.read_text())


def test_both_files_load_and_statics_match():
    loaded, unloaded = load_params(DEFAULT_PARAMS), load_params(UNLOADED_PARAMS)
    assert unloaded.trailer.sprung_mass < 0.3 * loaded.trailer.sprung_mass
    for p in (loaded, unloaded):
        front, rear, trailer = p.computed_static_loads()
        assert front == pytest.approx(p.static_loads.front_axle, rel=5e-3)
        assert rear == pytest.approx(p.static_loads.rear_axle, rel=5e-3)
        assert trailer == pytest.approx(p.static_loads.trailer_axle, rel=5e-3)
    # Mass balance: tractor axles + trailer axles carry the whole combination.
    p = loaded
    total = p.front_axle.mass + p.rear_axle.mass + p.chassis.mass + p.cab.mass
    total += p.trailer.sprung_mass + 3 * p.trailer.axle_mass
    carried = sum(p.computed_static_loads()[:2]) + 3 * p.computed_static_loads()[2]
    assert carried == pytest.approx(total, rel=1e-12)


def test_every_value_has_a_source(raw):
    for section, body in raw.items():
        if isinstance(body, dict) and "value" not in body:
            for key, leaf in body.items():
                assert str(leaf["source"]).strip(), f"{section}.{key}"


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda r: r["cab"].pop("mass"), "cab.mass"),
        (lambda r: r["cab"].pop("mount_height"), "cab.mount_height"),
        (lambda r: r["trailer"]["roll_center_height"].update(unit="mm"),
         "trailer.roll_center_height: unit must be 'm'"),
        (lambda r: r["cab"]["mass"].update(unit="g"), "cab.mass: unit must be 'kg'"),
        (lambda r: r["chassis"]["mass"].update(value=-5000.0),
         "chassis.mass: must not be negative"),
        (lambda r: r["front_axle"]["mass"].update(value=0), "front_axle.mass: must be positive"),
        (lambda r: r["tires"]["front_stiffness"].update(value=1e12), "tires.front_stiffness"),
        (lambda r: r["dampers"]["f_max"].update(value="lots"),
         "dampers.f_max: value must be a number"),
        (lambda r: r["cab"]["mass"].update(source=""), "cab.mass: empty source"),
        (lambda r: r["static_loads"]["front_axle"].update(value=7500.0), "static_loads.front_axle"),
        (lambda r: r["geometry"].update(bogus={"value": 1, "unit": "m", "source": "x"}),
         "geometry.bogus"),
    ],
)
def test_bad_values_name_the_key(raw, mutate, message):
    bad = copy.deepcopy(raw)
    mutate(bad)
    with pytest.raises(ParamsError, match=message.replace("(", r"\(").replace(".", r"\.")):
        params_from_dict(bad, "test.yaml")


def test_unreadable_file_names_the_file(tmp_path):
    with pytest.raises(ParamsError, match="nope.yaml"):
        load_params(tmp_path / "nope.yaml")


def test_load_yaml_file_defaults_and_names_what_it_reads(tmp_path):
    assert load_yaml_file(None, DEFAULT_PARAMS, "x", params_from_dict) == load_params()
    with pytest.raises(ParamsError, match=r"nope\.yaml: cannot read thing file"):
        load_yaml_file(tmp_path / "nope.yaml", DEFAULT_PARAMS, "thing file", params_from_dict)
