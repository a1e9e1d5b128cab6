"""A step never returns a state that fails its own health checks (issue 19, "The step").

The engine's check of the step's output is the lead engineer's; these tests pin the
behaviour and are expected to fail until it lands (strict xfail: flip them then)."""

import pytest
import torch

import torchmix as tm


@pytest.fixture(scope="module")
def scene():
    return tm.scenes.dam_break(dim=2, spacing=0.05)


@pytest.mark.xfail(strict=True, reason="engine health check: lead")
def test_a_runaway_particle_fails_the_same_step(scene):
    s = scene.initial_state()
    v = s.v.clone()
    v[0, 0] = 1e6  # m/s: leaves the domain within the step
    s = s.replace(v=v)
    s.validate()  # a valid input: finite, inside the domain
    with pytest.raises(tm.SimulationError, match=r"domain|non-finite"):
        tm.step(s)  # this step, not the next one


@pytest.mark.xfail(strict=True, reason="engine health check: lead")
def test_an_unconverged_pressure_solve_is_reported(scene):
    ok = tm.step(scene.initial_state())
    assert ok.info["converged"] is True
    # at most 2 Jacobi iterations towards an unreachable tolerance
    tight = scene.replace(tol_density=1e-12, tol_divergence=1e-12, min_iterations=1,
                          max_iterations=2)
    s = tm.step(tight.initial_state())
    assert s.info["density_iterations"] == 2
    assert s.info["converged"] is False
    assert torch.isfinite(s.x).all()
