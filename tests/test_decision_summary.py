"""The window summary: a physical estimate no model error could reach is not presented as
one (the onset of a sensor fault moves the twins' scores with the jump)."""

from __future__ import annotations

from fdi_service.monitor.decision import summary
from fdi_service.schema import PhysicalTestResult


def _phys(delta: float) -> PhysicalTestResult:
    return PhysicalTestResult(
        statistic=400.0, dof=1, threshold=10.0, p_value=0.0, alpha=1e-3, exceeded=True,
        filter_id=2, param="m22", delta=delta, delta_ci=0.1, detectable=0.01,
    )  # fmt: skip


def test_a_plausible_parameter_change_is_given_with_its_interval() -> None:
    text = summary(True, [2], ["physical:2:m22"], [_phys(0.012)])
    assert "filter 2: m22 off by +1.20 % (±10.00 %)" in text
    assert "not a model-parameter fault" not in text


def test_an_implausible_one_says_the_fault_is_of_another_kind() -> None:
    text = summary(True, [2], ["sensor:2:bias_x", "physical:2:m22"], [_phys(-1.95)])
    assert "m22 off by -195.00 %" in text and "not a model-parameter fault" in text
