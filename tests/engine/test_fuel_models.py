"""Fuel models: the thesis default (model 42) and the baselines."""

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from app.engine.fuel_models import thesis_default_model
from app.engine.signals import design_frame


def test_thesis_default_hand_computed_row():
    # 25 m/s, 0.4 m/s^2, 30 % pedal: v2 = 625/100 = 6.25
    # FM = 6.80 + 0.77*6.25 + 12.95*0.4 + 0.23*30 = 6.80 + 4.8125 + 5.18 + 6.9 = 23.6925 mg
    model = thesis_default_model()
    frame = design_frame([25.0], [0.4], [30.0])
    assert_allclose(model.predict(frame), [23.6925], rtol=1e-12)
    # with the driver's random intercept +1.2 and slopes (acc +2.0, pedal -0.05):
    # 23.6925 + 1.2 + 2.0*0.4 - 0.05*30 = 24.1925
    assert_allclose(model.predict(frame, np.array([1.2, 2.0, -0.05])), [24.1925], rtol=1e-12)


def test_thesis_default_contract_fields():
    model = thesis_default_model()
    assert model.response == "FM"
    assert model.random_terms == ("(Intercept)", "acc", "GasPedal")
    assert model.fixed_effects == {"(Intercept)": 6.80, "v2": 0.77, "acc": 12.95, "GasPedal": 0.23}
    assert_allclose(np.diag(model.random_cov), [1.46, 88.50, 0.004])
    # Table 8's D agrees with Table 5's SDs squared (1.21, 9.41, 0.07)
    assert_allclose(np.sqrt(np.diag(model.random_cov)), [1.21, 9.41, 0.07], atol=0.01)
    with pytest.raises(ValueError, match="random_effects"):
        model.predict(design_frame([25.0], [0.4], [30.0]), np.zeros(2))
    with pytest.raises(ValueError, match="GasPedal"):
        model.predict(pd.DataFrame({"v2": [1.0], "acc": [0.0]}))
