"""The names the issues fix for outside checks ("keep these names"), called as those checks
call them. Numbers are checked elsewhere; here a renamed field fails."""

import numpy as np

import gyrojax as gj


def test_array_filter_interface():
    params = gj.NoiseParams(N=np.array([0.01, 0.02]), K=np.array([1e-3, 2e-3]))
    model = gj.GyroArrayModel.from_noise(params, 100.0, 1e-2)
    assert model.N.shape == model.K.shape == (2,) and float(model.q_omega) == 1e-2
    F, Q, H, R = model.discrete()
    assert F.shape == Q.shape == (3, 3) and H.shape == (2, 3) and R.shape == (2, 2)
    assert model.x0.shape == (3,) and model.P0.shape == (3, 3)
    z = np.random.default_rng(0).normal(0.0, 0.1, (2000, 2))
    for steady in (False, True):
        res = gj.kalman_filter(model, z, mask=None, steady_state=steady)
        assert res.omega.shape == res.omega_var.shape == (2000,)
        assert res.bias.shape == (2000, 2)
    fused = gj.fused_noise(model)
    assert 0 < float(fused.N) < 0.01 and 0 < float(fused.K) < 1e-3
