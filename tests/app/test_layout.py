"""DEBUG_FLOAT_ARRAY layouts: pack/unpack round trip, missing fields, refusals."""

import math

import numpy as np
import pytest

from sanm_companion.mavlink import layout


@pytest.mark.parametrize("aid,fields", [(layout.SANM_ARRAY_ID, layout.SANM_FIELDS),
                                        (layout.TRUTH_ARRAY_ID, layout.TRUTH_FIELDS)])
def test_round_trip_every_field(aid, fields):
    rng = np.random.default_rng(0)
    vals = {name: (float(rng.normal()) if n == 1 else rng.normal(size=n)) for name, n, _ in fields}
    data = layout.pack(aid, vals)
    assert len(data) == layout.DEBUG_ARRAY_LEN
    back = layout.unpack(aid, data)
    for name, n, _ in fields:
        np.testing.assert_array_equal(np.atleast_1d(back[name]), np.atleast_1d(vals[name]))
    used = sum(n for _, n, _ in fields)
    assert data[used:] == [0.0] * (layout.DEBUG_ARRAY_LEN - used)


def test_missing_fields_are_nan_and_inputs_may_be_lists_or_scalars():
    data = layout.pack(layout.SANM_ARRAY_ID, {"e_x_m": [0.1, 0.2, 0.3], "f_d_N": 14})
    back = layout.unpack(layout.SANM_ARRAY_ID, data)
    np.testing.assert_array_equal(back["e_x_m"], [0.1, 0.2, 0.3])
    assert back["f_d_N"] == 14.0
    assert math.isnan(back["psi_R"]) and np.all(np.isnan(back["motor_cmd"]))


def test_refusals_name_the_field():
    with pytest.raises(KeyError, match="bogus"):
        layout.pack(layout.SANM_ARRAY_ID, {"bogus": 1.0})
    with pytest.raises(ValueError, match="motor_cmd"):
        layout.pack(layout.SANM_ARRAY_ID, {"motor_cmd": [0.1, 0.2]})
    with pytest.raises(KeyError, match="array_id 7"):
        layout.unpack(7, [0.0] * 58)
