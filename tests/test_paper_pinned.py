"""The cart-pole paper run is unchanged by the environment seam: the first three iterations of
the paper's settings (20,000 transitions, K = 500, 1,000 x 5,000-step evaluation, the default
compiled backend) give exactly the numbers the code before the seam gave (measured at commit
aceb009 with the same settings)."""

import pytest

from conftest import typed_config
from qmax import data, envs
from qmax import experiment as ex

# iteration -> (target_mean, policy_value, success_rate, fit_val_mse, fit_epochs), at aceb009
PINNED = {
    "baseline": [
        (12.191402845545985, 12.191402845545985, 0.0, 5.639307801175164e-06, 172.0),
        (35.64046718567406, 35.64046718567406, 0.0, 56.069541931152344, 568.0),
        (68.39924468856233, 68.39924468856233, 0.997, 26.13266944885254, 389.0),
    ],
    "max": [
        (12.191402845545985, 12.191402845545985, 0.0, 5.639307801175164e-06, 172.0),
        (35.725694151180946, 35.64046718567406, 0.0, 56.069541931152344, 568.0),
        (50.44440745675411, 50.022673649327885, 0.0, 26.07923126220703, 389.0),
    ],
    "fqi": [  # also: the fqi remedies at their defaults are plain fqi
        (1.7068973877329336, 12.191402845545985, 0.0, 5.639307801175164e-06, 172.0),
        (2.4916669220856686, 53.07670239849961, 0.0, 0.0013251261552795768, 130.0),
        (3.262862948182787, 74.33947042307753, 1.0, 0.0025778908748179674, 122.0),
    ],
}
KEYS = ("target_mean", "policy_value", "success_rate", "fit_val_mse", "fit_epochs")


@pytest.fixture(scope="module")
def paper_data(tmp_path_factory):
    return data.load_or_collect(envs.get("cartpole"), tmp_path_factory.mktemp("data"), 20000, 0)


@pytest.mark.slow
@pytest.mark.parametrize("mode", sorted(PINNED))
def test_paper_settings_reproduce_the_numbers_from_before_the_seam(paper_data, mode):
    env = envs.get("cartpole")
    cfg = typed_config(f"mode={mode}", "iterations=3")
    results = ex.run_loop(paper_data, cfg, env=env, model=envs.EquationsModel(env))
    got = [tuple(r.metrics[k] for k in KEYS) for r in results]
    assert got == PINNED[mode]
