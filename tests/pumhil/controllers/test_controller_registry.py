"""The built-ins in the registry (pumhil/controllers/registry.py); plugins: test_plugins.py."""

from __future__ import annotations

import pytest

from pumhil.controllers import (
    CONTROLLERS,
    AsmcController,
    AsmcParams,
    Controller,
    PidController,
    PidParams,
    SmcEsoController,
    make_controller,
)


def test_registry_names() -> None:
    assert CONTROLLERS == {"pid": PidController, "smc_eso": SmcEsoController, "asmc": AsmcController}
    for name, cls in CONTROLLERS.items():
        c = make_controller(name)
        assert isinstance(c, cls) and isinstance(c, Controller)
        assert c.name == name


def test_params_and_overrides() -> None:
    p = PidParams.paper_defaults(u_max_v=3.0)
    assert make_controller("pid", p).params is p
    c = make_controller("asmc", adapt_coupling=False, u_max_v=5.0)
    assert c.params.adapt_coupling is False and c.params.u_max_v == 5.0
    with pytest.raises(ValueError, match="u_max_v"):
        make_controller("asmc", u_max_v=-1.0)  # overrides are validated again
    with pytest.raises(TypeError, match="AsmcParams"):
        make_controller("asmc", p)
    assert make_controller("asmc", AsmcParams.paper_defaults()).name == "asmc"


@pytest.mark.parametrize(("name", "hint"), [("asmcc", "'asmc'"), ("smc-eso", "'smc_eso'"), ("PID", "'pid'")])
def test_unknown_name_suggests_the_closest(name: str, hint: str) -> None:
    with pytest.raises(ValueError) as err:
        make_controller(name)
    msg = str(err.value)
    assert repr(name) in msg and f"did you mean {hint}" in msg
    assert "known: pid, smc_eso, asmc, asmc_no_coupling" in msg


def test_unknown_name_without_a_close_match() -> None:
    with pytest.raises(ValueError,
                       match=r"unknown controller 'lqr'.*known: pid, smc_eso, asmc, asmc_no_coupling") as err:
        make_controller("lqr")
    assert "did you mean" not in str(err.value)


def test_the_paper_controllers_are_built_ins() -> None:
    from pumhil.controllers import registry
    from pumhil.offline.paper import CONTROLLER_NAMES, COUPLING_VARIANT

    assert registry.builtin_names() == (*CONTROLLER_NAMES, COUPLING_VARIANT)
    assert all(registry.info(n).builtin and registry.info(n).family for n in registry.builtin_names())
    assert registry.info(COUPLING_VARIANT).variant_of == "asmc"
    assert registry.build(COUPLING_VARIANT).params.adapt_coupling is False


def test_stage_factory_is_the_registry() -> None:
    """assembly.build_controller is a thin alias: the same parameters from the stage config."""
    from pumhil.config import load_stage
    from pumhil.controllers import registry
    from pumhil.controllers.assembly import build_controller

    stage = load_stage(None, ["controllers.asmc.projection=true", "controllers.delay_compensation_s=0.0002"])
    for name in registry.builtin_names():
        a, b = build_controller(name, stage, delay_compensation_s=None), registry.build(name, stage)
        assert a.params == b.params and b.params.delay_compensation_s == 0.0002
        c = build_controller(name, stage, delay_compensation_s=0.0004)
        assert c.params.delay_compensation_s == 0.0004
    assert registry.build("asmc", stage).params.theta_min_x is not None
    with pytest.raises(TypeError, match="no option 'gain'"):
        registry.build("pid", stage, gain=2.0)
