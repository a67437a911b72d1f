"""Scenario faults of every kind: the TOML forms, what the simulator and a running one are
given, and the errors of a wrong form (the shipped scenarios run end to end in CI)."""

from __future__ import annotations

from pathlib import Path

import pytest

from clients.scenario import ScenarioError, _sim_args, load
from vessel_sim.faults import fault_command

SCENARIOS = Path(__file__).resolve().parents[1] / "clients" / "scenarios"


def test_every_shipped_scenario_loads_and_its_faults_are_simulator_specs() -> None:
    kinds = set()
    for path in sorted(SCENARIOS.glob("*.toml")):
        sc = load(path)
        args = _sim_args(sc, "tcp/127.0.0.1:7447")
        specs = [args[i + 1] for i, a in enumerate(args) if a == "--fault"]
        assert len(specs) == len(sc.faults)
        for spec, f in zip(specs, sc.faults, strict=True):
            cmd = fault_command(spec, sc.fleet.fleet)  # what fleet-sim run parses
            assert cmd == f.command(sc.fleet.fleet).model_copy(update={"fleet": sc.fleet.fleet})
            kinds.add(cmd.kind)
    # the shipped set covers a model parameter, Q, R, a sensor bias and a latency
    assert {"param", "q_scale", "r_scale", "bias_x", "latency"} <= kinds


def _write(tmp_path: Path, fault: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(
        f'name = "x"\n[[faults]]\n{fault}\nstart = 10\n[[expect]]\nkind = "false_alarms"\n'
    )
    return p


@pytest.mark.parametrize(
    ("fault", "said"),
    [
        ('filter = 1\nkind = "bias_x"\nchange = 5', "names sensor_id, not filter_id"),
        ('sensor = 1\nkind = "q_scale"\nchange = 5', "names filter_id, not sensor_id"),
        ('filter = 1\nkind = "r_scale"\nchange = -1', "must be a factor"),
        ('filter = 1\nkind = "q_scale"\nparam = "d11"\nchange = 2', "param is given with kind"),
        ('sensor = 0\nkind = "latency"\nchange = "soon"', "could not convert"),
    ],
)
def test_a_wrong_fault_form_is_one_line_naming_what_is_wrong(
    tmp_path: Path, fault: str, said: str
) -> None:
    with pytest.raises(ScenarioError, match=said) as exc:
        load(_write(tmp_path, fault))
    assert "\n" not in str(exc.value) and "faults.0" in str(exc.value)


def test_a_raised_expectation_needs_its_test(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('name = "x"\n[[expect]]\nkind = "raised"\nfilter = 2\n')
    with pytest.raises(ScenarioError, match="needs test"):
        load(p)
