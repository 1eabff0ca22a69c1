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


def _coupled_velocity(weights):
    """A velocity field that mixes rows and features (like attention over the chunk): v = W x."""
    calls = []

    def velocity(tau, x):
        calls.append((tau, x["action"].clone()))
        a = x["action"]
        return {"action": torch.einsum("hg,bgd->bhd", weights, a) + tau}

    return velocity, calls


def test_inpainting_with_no_prefix_is_plain_sampling_bit_for_bit():
    import pytest

    g = torch.Generator().manual_seed(0)
    w = torch.randn(8, 8, generator=g) * 0.3
    x0 = {"action": torch.randn(2, 8, 5, generator=g), "torque": torch.randn(2, 8, 3, generator=g)}
    for flow in (CLEAN_AT_ONE, NOISE_AT_ONE):
        plain = flow.integrate(_coupled_velocity(w)[0], dict(x0), 4)
        for prefix in (None, {}, {"action": torch.zeros(2, 0, 5)}):
            out = flow.integrate(_coupled_velocity(w)[0], dict(x0), 4, prefix=prefix)
            assert all(torch.equal(out[k], plain[k]) for k in plain)
        with pytest.raises(ValueError, match=r"prefix 'action' must be \[B, k, d\]"):
            flow.integrate(_coupled_velocity(w)[0], dict(x0), 4, prefix={"action": torch.zeros(2, 9, 5)})
        with pytest.raises(KeyError, match="prefix names 'wrench'"):
            flow.integrate(_coupled_velocity(w)[0], dict(x0), 4, prefix={"wrench": torch.zeros(2, 1, 5)})


def test_inpainting_keeps_the_committed_rows_and_the_free_rows_follow_them():
    """The known rows come out exactly as given; the velocity always sees them on the path from
    the sample's own noise to them; the free rows differ from plain sampling (they read the prefix)."""
    g = torch.Generator().manual_seed(1)
    w = torch.randn(8, 8, generator=g) * 0.3
    eps = torch.randn(2, 8, 5, generator=g)
    known = torch.randn(2, 3, 4, generator=g)  # first 3 rows, first 4 of 5 features
    for flow in (CLEAN_AT_ONE, NOISE_AT_ONE):
        velocity, calls = _coupled_velocity(w)
        out = flow.integrate(velocity, {"action": eps.clone()}, 5, prefix={"action": known})["action"]
        assert torch.equal(out[:, :3, :4], known)
        for tau, seen in calls:
            expect = flow.interpolate(known, eps[:, :3, :4], torch.full((2,), tau))
            torch.testing.assert_close(seen[:, :3, :4], expect)
        plain = flow.integrate(_coupled_velocity(w)[0], {"action": eps.clone()}, 5)["action"]
        assert not torch.allclose(out[:, 3:], plain[:, 3:])
