"""Flow matching: both time conventions and the Beta time sampler."""

import torch

from moss_core.flow import CLEAN_AT_ONE, NOISE_AT_ONE


def test_beta_time_sampling_matches_its_moments_and_the_generator():
    from moss_core.flow import sample_beta

    for a, b in ((1.5, 1.0), (2.0, 3.0)):
        x = sample_beta(a, b, 200_000, torch.Generator().manual_seed(0))
        assert abs(float(x.mean()) - a / (a + b)) < 3e-3
        var = a * b / ((a + b) ** 2 * (a + b + 1))
        assert abs(float(x.var()) - var) < 3e-3
        y = sample_beta(a, b, 200_000, torch.Generator().manual_seed(0))
        assert torch.equal(x, y)  # reproducible from the generator, also for b != 1


def test_conventions_integrate_from_noise_to_data():
    """A perfect velocity field carries the noise exactly to the data in either convention."""
    x, eps = torch.randn(4, 6), torch.randn(4, 6)
    for flow in (CLEAN_AT_ONE, NOISE_AT_ONE):
        z = eps.clone()
        for tau, dt in flow.schedule(5):
            assert torch.allclose(flow.interpolate(x, eps, torch.full((4,), tau)), z, atol=1e-5)
            z = z + dt * flow.target(x, eps)
        torch.testing.assert_close(z, x, atol=1e-5, rtol=1e-5)
        assert torch.equal(flow.interpolate(x, eps, torch.full((4,), flow.clean_time)), x)
