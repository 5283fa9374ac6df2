"""The cart-pole paper run is pinned: the first three iterations of the paper's settings (20,000
transitions, K = 500, 1,000 x 5,000-step evaluation, the default compiled backend) give exactly
these numbers on this kind of machine.

They were re-pinned when the compiled kernels were rewritten (issue 16: greedy policy and fit epoch
generated per network shape, their float32 sums over the hidden units in vector lanes). The row
kernels before gave other numbers (at aceb009: iteration 0's target mean 12.1914 against 13.7348
here) because the run is chaotic in rounding: Q_0 fits the immediate rewards, its action gap is
~1e-3, so a reordered float32 sum changes the fit's early-stopping epoch and then pi_0's choices.
The paper sweep's statistics on the new kernels are in README "The same sweep on the generated
kernels (commit f2dad6b)".

Iteration 2 moved once more (in the 4th significant digit of its target mean: 67.39423 before)
when the rollout kernels began to advance 4 rows together: the compiler vectorises the greedy
policy's sum over the hidden units of the new loop in another order, so a few rollouts' near-tie
choices went the other way. Iterations 0 and 1, and every fit, are unchanged.

Pins per CPU: the float32 sums of the compiled kernels run in the vector's lanes, whose width and
fused multiply-adds LLVM picks for the CPU it compiles for (numba's target: LLVM's name of the
host CPU, e.g. ``znver5``), so the numbers are pinned by that name. An AVX2-only machine (AMD
EPYC, where these tests ran from December 2026) rounds the first fit's validation error and
iteration 2's near-tie rollouts differently from the machine the numbers were first pinned on
(AVX-512, inferred from its fused relu gradients). An AMD EPYC of the Zen 5 family (``znver5``,
AVX-512 as well) rounds the first fit's sums differently from both: its first fit stops at
another epoch, and from there every number differs. The CPU names of the first two machines were
not recorded, so their pins stay keyed by torch's ``get_cpu_capability()`` and are used for a
CPU whose name has no pins. A CPU with neither fails with its name and the numbers it got, to be
pinned after a look."""

import os

import llvmlite.binding
import pytest
import torch

from conftest import typed_config
from qmax import data, envs, loop
from qmax.models import EquationsModel

# mode -> iteration -> (target_mean, policy_value, success_rate, fit_val_mse, fit_epochs)
# by LLVM's name of the CPU
PINNED_BY_CPU = {
    "znver5": {  # AMD EPYC (Zen 5), December 2026
        "baseline": [
            (8.203472320390555, 8.203472320390555, 0.0, 6.643856977461837e-06, 136.0),
            (56.98711847237225, 56.98711847237225, 0.005, 18.917503356933594, 644.0),
            (63.26216757433985, 63.26216757433985, 0.0, 57.93687057495117, 535.0),
        ],
        "max": [
            (8.203472320390555, 8.203472320390555, 0.0, 6.643856977461837e-06, 136.0),
            (56.995069205686406, 56.98711847237225, 0.005, 18.917503356933594, 644.0),
            (73.49774720482596, 69.77015981413966, 1.0, 54.938812255859375, 818.0),
        ],
        "fqi": [
            (1.7067168531052426, 8.203472320390555, 0.0, 6.643856977461837e-06, 136.0),
            (2.489957560072921, 30.825945940831, 0.0, 0.0013088552514091134, 101.0),
            (3.246194233620043, 73.3504471908252, 0.0, 0.001876352820545435, 361.0),
        ],
    },
}
# by torch's CPU capability, for the machines whose CPU name was not recorded
PINNED_BY_CAPABILITY = {
    "AVX512": {
        "baseline": [
            (13.734833677094832, 13.734833677094832, 0.0, 5.009095275454456e-06, 215.0),
            (58.101110722011605, 58.101110722011605, 0.463, 73.84818267822266, 597.0),
            (67.39405438143037, 67.39405438143037, 0.019, 133.11074829101562, 572.0),
        ],
        "max": [
            (13.734833677094832, 13.734833677094832, 0.0, 5.009095275454456e-06, 215.0),
            (58.117618456383326, 58.101110722011605, 0.463, 73.84818267822266, 597.0),
            (69.81233670330334, 67.65261362352918, 0.088, 132.37747192382812, 572.0),
        ],
        "fqi": [  # also: the fqi remedies at their defaults are plain fqi
            (1.7064305987524497, 13.734833677094832, 0.0, 5.009095275454456e-06, 215.0),
            (2.490613721810084, 55.10769541433047, 0.0, 0.0013145095435902476, 87.0),
            (3.2514921441763303, 73.3938245570573, 0.0, 0.0016921987989917397, 241.0),
        ],
    },
    "AVX2": {
        "baseline": [
            (13.734833677094832, 13.734833677094832, 0.0, 5.009094365959754e-06, 215.0),
            (58.101110722011605, 58.101110722011605, 0.463, 73.84818267822266, 597.0),
            (67.39423443913444, 67.39423443913444, 0.019, 133.1107635498047, 572.0),
        ],
        "max": [
            (13.734833677094832, 13.734833677094832, 0.0, 5.009094365959754e-06, 215.0),
            (58.117618456383326, 58.101110722011605, 0.463, 73.84818267822266, 597.0),
            (69.81233670330334, 67.65261362352918, 0.088, 132.37747192382812, 572.0),
        ],
        "fqi": [
            (1.7064305987096686, 13.734833677094832, 0.0, 5.009094365959754e-06, 215.0),
            (2.4906136737275957, 55.10757681194588, 0.0, 0.0013145094271749258, 87.0),
            (3.251119099953052, 73.47387473152965, 0.0, 0.001693589729256928, 241.0),
        ],
    },
}
KEYS = ("target_mean", "policy_value", "success_rate", "fit_val_mse", "fit_epochs")


@pytest.fixture(scope="module")
def paper_data(tmp_path_factory):
    return data.load_or_collect(envs.get("cartpole"), tmp_path_factory.mktemp("data"), 20000, 0)


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.parametrize("mode", ["baseline", "fqi", "max"])
def test_paper_settings_reproduce_the_pinned_numbers(paper_data, mode):
    env = envs.get("cartpole")
    cfg = typed_config(f"mode={mode}", "iterations=3")
    results = loop.run_loop(paper_data, loop.Settings.of(cfg), env=env, model=EquationsModel(env))
    got = [tuple(r.metrics[k] for k in KEYS) for r in results]
    name = os.environ.get("NUMBA_CPU_NAME") or llvmlite.binding.get_host_cpu_name()
    capability = torch.backends.cpu.get_cpu_capability()
    pinned = PINNED_BY_CPU.get(name) or PINNED_BY_CAPABILITY.get(capability)
    if pinned is None:
        pytest.fail(f"no numbers pinned for CPU {name} ({capability}); this machine gives {got}")
    assert got == pinned[mode], f"CPU {name} ({capability}) gives {got}"
