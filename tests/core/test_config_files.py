"""Controller and vehicle files: good files load, bad ones are refused naming file and key."""

import numpy as np
import pytest

from sanm_companion.config.controller_file import load_controller_config
from sanm_companion.config.validate import ConfigError
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.settings import default_centres


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_default_controller_file_loads_with_documented_values():
    c = load_controller_config("default")
    np.testing.assert_array_equal(c.k_p_s2, [16, 16, 16])
    assert c.sanm.network_x.neurons == 5 and c.sanm.slices.mass == (True, True, True)
    assert c.source.endswith("default.toml")


@pytest.mark.parametrize("text,key,msg", [
    ("[position]\nk_p_s2 = [16, 16]\n", "position.k_p_s2", "expected 3 numbers"),
    ("[position]\nk_p_s2 = [16, -1, 16]\n", "position.k_p_s2[1]", "must be >"),
    ("[attitude]\nk_R_s2 = 'high'\n", "attitude.k_R_s2", "expected a number"),
    ("[sanm]\neta_mass = 2.0\n", "sanm.eta_mass", "unknown key"),
    ("[sanm]\nc_R_s = 40.0\n", "sanm.c_R_s", "outside the paper's condition c_R < 3.1058"),
    ("[sanm.slices]\nmass = [true, 1, true]\n", "sanm.slices.mass", "3 booleans"),
    ("[sanm.network_x]\nneurons = 3\ncentres = [[0, 0], [1, 1]]\n", "sanm.network_x.centres", "2 centres given"),
    ("[sanm.network_R]\nwidths = [1, 1, 0, 1, 1]\n", "sanm.network_R.widths[2]", "must be >"),
    ("[sanm]\ndt_max_s = nan\n", "sanm.dt_max_s", "finite"),
    ("[gains]\nk = 1\n", "gains", "unknown key"),
])
def test_bad_controller_file_refused_with_file_and_key(tmp_path, text, key, msg):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_controller_config(p)
    assert e.value.file == str(p)
    assert e.value.key == key
    assert msg in str(e.value) and str(p) in str(e.value)


def test_missing_and_malformed_files_refused(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_controller_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_controller_config(write(tmp_path, "[position\nk=1"))


def test_vehicle_files_and_refusals(tmp_path):
    iris = load_vehicle("iris")
    assert iris.mass_kg == 1.5 and len(iris.rotors) == 4
    assert [r.spin for r in iris.rotors] == ["ccw", "ccw", "cw", "cw"]   # PX4 quad-X
    good = (tmp_path / "v.toml")
    with open(load_vehicle.__globals__["resolve_config"]("iris", "vehicles")) as fh:
        base = fh.read()
    good.write_text(base.replace("mass_kg = 1.5", "mass_kg = 1.5\nmass_lb = 3.3"))
    with pytest.raises(ConfigError, match="mass_lb: unknown key"):
        load_vehicle(good)
    good.write_text(base.replace('spin = "cw"', 'spin = "clockwise"', 1))
    with pytest.raises(ConfigError, match=r"rotor\[2\].spin"):
        load_vehicle(good)
    good.write_text(base.replace("omega_max_rad_s = 1100.0", "omega_max_rad_s = 700.0"))
    with pytest.raises(ConfigError, match="cannot hover"):
        load_vehicle(good)


@pytest.mark.parametrize("n", [1, 3, 5, 9, 25])
def test_default_centres_cover_the_unit_square(n):
    c, w = default_centres(n)
    assert c.shape == (n, 2) and w.shape == (n,) and np.all(w > 0)
    assert np.all(np.abs(c) <= 1.0)
    if n > 1:
        assert c.min() == -1.0 and c.max() == 1.0


@pytest.mark.parametrize("n", [3, 9, 25])
def test_neuron_sweep_keeps_the_effective_adaptation_gain(n):
    """gamma |h(0)|^2 (the rate phi_bar moves per unit of E^T P B at zero error) is the
    same for every neuron count; checked against the summed squared activations."""
    import numpy as np

    from sanm_companion.core.sanm import rbf
    from sanm_companion.core.settings import origin_gain
    base = load_controller_config("default")
    swept = base.with_sanm(neurons=n)
    for net0, net1, g0, g1 in ((base.sanm.network_x, swept.sanm.network_x, base.sanm.gamma_x, swept.sanm.gamma_x),
                               (base.sanm.network_R, swept.sanm.network_R, base.sanm.gamma_R, swept.sanm.gamma_R)):
        h0 = rbf(np.zeros(2), net0.centres, net0.widths)
        h1 = rbf(np.zeros(2), net1.centres, net1.widths)
        assert origin_gain(net1) == pytest.approx(float(h1 @ h1))
        np.testing.assert_allclose(g1 * float(h1 @ h1), g0 * float(h0 @ h0), rtol=1e-12)
    raw = base.with_sanm(neurons=n, keep_gain=False)
    np.testing.assert_array_equal(raw.sanm.gamma_x, base.sanm.gamma_x)
