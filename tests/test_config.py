"""Configuration: every default in one package, and values that make no physical sense
rejected where they are built."""

from __future__ import annotations

import dataclasses

import pytest

from formula_mpc import config
from formula_mpc.config import (
    APFConfig,
    BarrierFilterConfig,
    ClfConfig,
    LeaderConfig,
    SimConfig,
    config_from_dict,
)


@pytest.mark.parametrize(
    ("cls", "field", "value"),
    [
        (BarrierFilterConfig, "alpha1", -1.0),
        (BarrierFilterConfig, "margin", -0.01),
        (ClfConfig, "beta", 0.0),
        (APFConfig, "influence_distance", float("nan")),
        (LeaderConfig, "cruise_speed", 0.0),
        (SimConfig, "dt", float("inf")),
        (SimConfig, "safety_distance", -0.05),
    ],
)
def test_unphysical_values_are_rejected_with_the_field_named(
    cls: type, field: str, value: float
) -> None:
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field} must be"):
        cls(**{field: value})


def test_zero_margins_are_allowed_where_zero_means_none() -> None:
    assert BarrierFilterConfig(margin=0.0).margin == 0.0
    assert SimConfig(safety_distance=0.0).safety_distance == 0.0


def test_every_exported_config_builds_with_its_defaults_and_round_trips() -> None:
    classes = [getattr(config, name) for name in config.__all__]
    dataclasses_ = [c for c in classes if dataclasses.is_dataclass(c)]
    assert len(dataclasses_) == 11
    for cls in dataclasses_:
        default = cls()
        data = config.config_to_dict(default)
        # Nested configs (TrainConfig's robot and filter) need the class's own reader.
        rebuilt = cls.from_dict(data) if hasattr(cls, "from_dict") else config_from_dict(cls, data)
        assert rebuilt == default


@pytest.mark.parametrize(
    ("cls", "data", "message"),
    [
        (BarrierFilterConfig, 1, "must be a mapping"),
        (BarrierFilterConfig, {"alpha1": "2"}, r"BarrierFilterConfig\.alpha1 must be a number"),
        (LeaderConfig, {"cruise_speed": True}, r"cruise_speed must be a number"),
        (SimConfig, {"dt": None}, r"SimConfig\.dt must be a number"),
        (config.DeadlockConfig, {"enabled": 1}, r"enabled must be true or false"),
        (config.BarrierChoice, {"weights": 3}, r"weights must be a string"),
        (config.TrainConfig, {"max_duration": "long"}, r"max_duration must be a number"),
    ],
)
def test_overrides_of_the_wrong_type_are_rejected_with_the_field_named(
    cls: type, data: object, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        config_from_dict(cls, data)  # type: ignore[arg-type]


def test_integer_overrides_of_real_fields_and_optional_values_are_accepted() -> None:
    assert config_from_dict(BarrierFilterConfig, {"alpha1": 3}).alpha1 == 3
    assert config_from_dict(config.TrainConfig, {"max_duration": 6.0}).max_duration == 6.0
    assert config_from_dict(config.TrainConfig, {"max_duration": None}).max_duration is None
    assert config_from_dict(config.BarrierChoice, {"weights": "w.safetensors"}).weights


def test_a_removed_field_of_an_old_run_is_dropped_with_a_warning() -> None:
    from formula_mpc.config import LeaderConfig

    with pytest.warns(UserWarning, match="lookahead"):
        leader = config_from_dict(LeaderConfig, {"lookahead": 0.4, "cruise_speed": 0.2})
    assert leader == LeaderConfig(cruise_speed=0.2)
    with pytest.raises(ValueError, match="unknown LeaderConfig"):
        config_from_dict(LeaderConfig, {"look_ahead": 0.4})


def test_training_refuses_a_certificate_resolution_the_loader_would_refuse() -> None:
    from formula_mpc.config import TrainConfig

    with pytest.raises(ValueError, match="certificate_resolution"):
        TrainConfig(certificate_resolution=5e-6)
    with pytest.raises(ValueError, match="certificate_resolution"):
        TrainConfig(certificate_resolution=0.02)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon_steps", 10**6),
        ("horizon_steps", 0),
        ("max_iterations", 10**7),
        ("step_tolerance", -1.0),
        ("step_tolerance", float("nan")),
        ("qp_tolerance", 0.0),
        ("reference_max_iterations", 0),
        ("input_weights", ("a", 1.0)),
    ],
)
def test_mpc_settings_that_ask_for_unbounded_work_are_refused(field: str, value: object) -> None:
    from formula_mpc.config import MPCCBFConfig, MPCConfig

    for cls in (MPCConfig, MPCCBFConfig):
        with pytest.raises(ValueError, match=field):
            cls(**{field: value})
    with pytest.raises(ValueError, match="error_weights"):
        MPCConfig(error_weights=(1.0, float("inf"), 1.0, 1.0))


def test_a_huge_horizon_from_the_command_line_is_one_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from formula_mpc.cli import main

    params = '{"mpc": {"horizon_steps": 100000000}}'
    code = main(["run", "--scenario", "paper-2", "--controller", "formula", "--params", params])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "horizon_steps" in err[0]


@pytest.mark.parametrize(
    ("group", "field", "value", "needs"),
    [
        ("MPCConfig", "error_weights", "abcd", "a list of 4 finite numbers"),
        ("MPCConfig", "error_weights", [1.0, 1.0, 1.0], "a list of 4 finite numbers"),
        ("MPCConfig", "input_weights", [1.0, float("nan")], "got [1.0, NaN]"),
        ("MPCConfig", "input_weights", [True, 1.0], "a list of 2 finite numbers"),
        ("MPCCBFConfig", "input_weights", {"a": 1}, "a list of 2 finite numbers"),
        ("DeadlockConfig", "turn_angle", float("inf"), "a finite number, got inf"),
        ("LeaderConfig", "cruise_speed", 10**400, "a finite number, got an integer of about"),
        ("MPCConfig", "error_weights", [10**400, 1, 1, 1], "a list of 4 finite numbers"),
    ],
)
def test_tuple_and_non_finite_overrides_are_type_checked_in_every_group(
    group: str, field: str, value: object, needs: str
) -> None:
    cls = getattr(config, group)
    with pytest.raises(ValueError, match=f"{group}.{field} must be") as info:
        config_from_dict(cls, {field: value})
    assert needs in str(info.value)


def test_a_list_for_a_tuple_field_becomes_a_tuple() -> None:
    built = config_from_dict(config.MPCConfig, {"input_weights": [2, 0.5]})
    assert built.input_weights == (2, 0.5)
    assert isinstance(built.input_weights, tuple)
