"""ExperienceOptions: one set of options for the CLI, scripts and the add-on (round trip through quake build's flags)."""
from __future__ import annotations

import pytest

from quake_addon.errors import UsageError
from quake_addon.experience.options import ExperienceOptions
from quake_addon.seismic.building import BuildingModel


def _parse(argv):
    from quake_addon.blender.experience import build_parser
    return ExperienceOptions.from_args(build_parser().parse_args(["scene", "--quake", "r.csv", "--out", "x", *argv]))


@pytest.mark.parametrize("opt", [
    ExperienceOptions(),
    ExperienceOptions(intensity="6+", duration_s=20.0, window_s=40.0, taper_s=1.5, azimuth_deg=30.0, fps=90,
                      substeps=3, iterations=50, settle_s=1.0, stability_s=5.0, lead_in_s=0.5, posture="standing",
                      eye_height=1.7, rule="thesis", seed=7, render="preview", frames=(3, 9), layout="per_eye",
                      axes=["NS", "EW", "UD"], record_format="peer-at2", kiknet_sensor="borehole"),
    ExperienceOptions(intensity="5-", building=BuildingModel(storeys=8, kind="steel", damping=0.03), storey=5,
                      physics_only=True),
])
def test_options_survive_the_command_line(opt):
    back = _parse(opt.to_argv())
    assert back.fingerprint_dict() == opt.fingerprint_dict()
    assert (back.render, back.layout) == (opt.render, opt.layout)
    assert (tuple(int(x) for x in back.frames.split("-")) if back.frames else None) == \
        (tuple(opt.frames) if opt.frames else None)


@pytest.mark.parametrize("change, flag", [
    ({"rule": "loud"}, "--rule"), ({"posture": "lying"}, "--posture"), ({"render": "cinema"}, "--render"),
    ({"duration_s": 0}, "--duration"), ({"eye_height": 3.0}, "--eye-height"), ({"fps": 0}, "--fps"),
    ({"physics_only": True, "render": "preview"}, "--physics-only"), ({"layout": "anaglyph"}, "--layout")])
def test_a_bad_option_is_one_line_naming_its_flag(change, flag):
    with pytest.raises(UsageError) as err:
        ExperienceOptions(**change).validate()
    assert str(err.value).startswith(flag) and "\n" not in str(err.value)


def test_output_only_options_do_not_change_the_fingerprint():
    a = ExperienceOptions(intensity="6-")
    assert a.fingerprint_dict() == a.replace(render="final", frames=(1, 5), layout="per_eye").fingerprint_dict()
    assert a.fingerprint_dict() != a.replace(seed=1).fingerprint_dict()
