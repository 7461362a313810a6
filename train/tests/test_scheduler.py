import pytest
import torch
from safetensors.torch import load_file

from train import parity
from train.diffusion.scheduler import Scheduler, SchedulerConfig


def test_fixture_is_current(tmp_path):
    parity.scheduler_fixture(tmp_path)
    for f in ["scheduler_io.safetensors", "scheduler_flow_io.safetensors"]:
        ours, shipped = load_file(str(tmp_path / f)), load_file(str(parity.FIXTURES / f))
        assert ours.keys() == shipped.keys()
        for k in ours:
            assert torch.allclose(ours[k], shipped[k], atol=1e-5), f"{f} {k}: rerun python -m train.parity"


@pytest.mark.parametrize("pred", ["epsilon", "v"])
def test_true_target_recovers_x0_and_steps_land_on_it(pred):
    s = Scheduler(SchedulerConfig(prediction=pred))
    x0, eps = torch.randn(2, 4, 8, 8), torch.randn(2, 4, 8, 8)
    ts = s.set_timesteps(4)
    assert ts == [999, 749, 499, 249]
    x = s.add_noise(x0, eps, torch.tensor([ts[0]] * 2))
    for t in ts:  # with the true target every DDIM step stays on the path to x0
        out = s.target(x0, eps, torch.tensor([t] * 2))
        x, x0_hat = s.step(out, t, x)
        assert torch.allclose(x0_hat, x0, atol=1e-3)
    assert torch.allclose(x, x0, atol=1e-3)


def test_strength_and_bad_arguments():
    s = Scheduler(SchedulerConfig())
    assert s.set_timesteps(8, 0.5) == [499, 374, 249, 124]
    assert s.set_timesteps(1) == [999]
    for bad in [(0, 1.0), (8, 0.0), (2000, 1.0)]:
        with pytest.raises(ValueError):
            s.set_timesteps(*bad)
    with pytest.raises(ValueError):
        SchedulerConfig(beta_start=0.5, beta_end=0.1).validate()
    with pytest.raises(ValueError):
        SchedulerConfig.from_dict({"bogus": 1})
