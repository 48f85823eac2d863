"""Every sampling rule or noise option beyond the first ones is a sampling default the checkpoint carries and a
policy keyword that overrides it: out of the config fingerprint (changing it never changes the trained function),
out of the hashed fields at its default (models cached before the option keep their keys), and named in the
policy's ``describe`` only when on (rollout folders written before the option stay resumable)."""

from __future__ import annotations

import pytest
from sampler_fixtures import one_thread, tiny_model  # noqa: F401 (autouse fixture)

from niva.model.config import SAMPLING_FIELDS, ConfigError, NivaConfig
from niva.model.provenance import config_fingerprint
from niva.sim.niva_policy import NivaPolicy
from niva.sim.sampler import SamplerOptions

# (policy keyword / SamplerOptions field, a value that is on, its off default, checkpoint fields it needs, a value
# out of bounds or None)
OPTIONS = [
    ("gap_brake", 3.0, 0.0, dict(sample_safety_gap=2.0), None),
    ("noise_rho", 0.5, 0.0, dict(sample_noise="fresh"), 1.0),
    ("road_guard_pivot", 0.3, 0.0, dict(sample_road_guard=True), 0.7),
    ("gap_heading", 60.0, 180.0, dict(sample_safety_gap=2.0), 200.0),
    ("centre_line_guard", True, False, {}, None),
    ("lane_keep", 0.3, 0.0, {}, 1.5),
    ("red_light_brake", 3.0, 0.0, {}, -1.0),
]


@pytest.mark.parametrize("name,on,off,needs,out_of_bounds", OPTIONS, ids=[o[0] for o in OPTIONS])
def test_a_sampling_option_is_a_checkpoint_default_and_an_override(name, on, off, needs, out_of_bounds):
    field = f"sample_{name}"
    assert field in SAMPLING_FIELDS
    assert getattr(NivaConfig(), field) == off and getattr(SamplerOptions(), name) == off  # off unless asked
    cfg = NivaConfig.profile("cpu")
    assert config_fingerprint(cfg) == config_fingerprint(cfg.replace(**{field: on}))
    assert field not in cfg.replace(**{field: off}).hashed_fields()
    model = tiny_model(action_space="kinematic")
    model.cfg = model.cfg.replace(**needs, **{field: on})
    assert getattr(NivaPolicy(model=model).options, name) == on
    assert getattr(NivaPolicy(model=model, **{name: off}).options, name) == off
    assert NivaPolicy(model=model).describe()[name] == on
    assert name not in NivaPolicy(model=model, **{name: off}).describe()
    if out_of_bounds is not None:
        with pytest.raises(ConfigError, match=field):
            cfg.replace(**{field: out_of_bounds})
        with pytest.raises(ValueError, match=name):
            SamplerOptions(**{name: out_of_bounds})
