"""Parameters (one definition) and presets (files): validation, round trips, atomic writes."""

from __future__ import annotations

import dataclasses
import json
import math
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaitlab.core.params import (
    GAIT_NAMES,
    PARAM_SPECS,
    SPEC_BY_NAME,
    GaitParams,
    params_from_display,
    parse_assignment,
)
from gaitlab.errors import ParameterError, PresetError
from gaitlab.resources import bundled_dir
from gaitlab.robot.presets import (
    Preset,
    PresetExistsError,
    PresetLibrary,
    load_preset,
    preset_from_json,
    preset_to_json,
    save_preset,
)

REQUIRED = [
    "gait",
    "omega_sw",
    "beta",
    "alpha",
    "mu",
    "a",
    "eta",
    "stride_length",
    "stride_height",
    "direction",
    "turn_radius",
    "turn_direction",
    "body_height",
]


def test_the_spec_table_is_the_dataclass():
    fields = [f.name for f in dataclasses.fields(GaitParams)]
    assert fields == [s.name for s in PARAM_SPECS]
    assert set(REQUIRED) <= set(fields)
    for spec in PARAM_SPECS:
        assert spec.help and spec.label
        assert spec.check(spec.default) == spec.default
    assert SPEC_BY_NAME["direction"].shown_unit == "deg"


@pytest.mark.parametrize(
    "values,key",
    [
        ({"stride_length": "0.06"}, "stride_length"),
        ({"stride_length": 1.0}, "stride_length"),
        ({"beta": float("nan")}, "beta"),
        ({"omega_sw": float("inf")}, "omega_sw"),
        ({"direction": 181.0}, "direction"),
        ({"turn_direction": 2}, "turn_direction"),
        ({"turn_direction": 1.0}, "turn_direction"),
        ({"gait": "canter"}, "gait"),
        ({"gait": 3}, "gait"),
        ({"eta": True}, "eta"),
        ({"stride_lenght": 0.06}, "stride_lenght"),
        ({"gait": "custom"}, "phase_offsets"),
        ({"gait": "custom", "phase_offsets": [0, 90, 180]}, "phase_offsets"),
    ],
)
def test_bad_values_name_the_key(values, key):
    with pytest.raises(ParameterError, match=key):
        params_from_display(values)


def test_display_units_convert_in_one_place():
    p = params_from_display({"direction": 90.0})
    assert p.direction == pytest.approx(math.pi / 2)
    assert p.to_display()["direction"] == 90.0
    assert parse_assignment("direction=-45") == ("direction", pytest.approx(-math.pi / 4))
    assert parse_assignment(" stride_length = 0.08 ") == ("stride_length", 0.08)
    assert parse_assignment("gait=walk") == ("gait", "walk")
    for bad in ("stride_length", "=3", "nope=1", "beta=fast", "turn_direction=0.5"):
        with pytest.raises(ParameterError):
            parse_assignment(bad)


def test_derived_quantities():
    p = GaitParams()
    assert p.duty_factor == pytest.approx(2 / 3)
    assert p.cycle_period == pytest.approx(0.375)  # ERRATA: omega_sw = 4 pi, beta = 2


def _value(spec):
    if spec.kind == "float":
        return st.floats(spec.low, spec.high, allow_nan=False, allow_infinity=False)
    return st.sampled_from(spec.choices)


_params = st.fixed_dictionaries(
    {s.name: _value(s) for s in PARAM_SPECS if s.kind != "offsets" and s.name != "gait"}
    | {"gait": st.sampled_from([g for g in GAIT_NAMES if g != "custom"])}
).map(lambda d: GaitParams(**d))


@settings(max_examples=60, deadline=None)
@given(params=_params)
def test_save_then_load_reproduces_parameters_exactly(tmp_path_factory, params):
    path = tmp_path_factory.mktemp("p") / "mine.json"
    save_preset(path, Preset("mine", params, "x"))
    loaded = load_preset(path)
    assert loaded.params == params  # bit for bit, degrees included
    assert preset_to_json(loaded) == path.read_text()


def test_custom_offsets_round_trip(tmp_path):
    p = params_from_display({"gait": "custom", "phase_offsets": [0, 90, 180, 270]})
    save_preset(tmp_path / "c.json", Preset("c", p))
    assert load_preset(tmp_path / "c.json").params == p


TABLE2 = {
    "walk": (4 * math.pi, 0.06, 0.06),
    "trot": (4 * math.pi, 0.06, 0.06),
    "pace": (4 * math.pi, 0.06, 0.06),
    "gallop": (6 * math.pi, 0.08, 0.08),
}


def test_bundled_presets_are_table2():
    lib = PresetLibrary(user_dir=None)
    assert lib.bundled_names() == sorted(TABLE2)
    assert lib.names()[:4] == ["walk", "trot", "pace", "gallop"]
    for path in sorted(bundled_dir("presets").glob("*.json")):
        preset = load_preset(path)
        omega, s_l, s_h = TABLE2[preset.name]
        p = preset.params
        assert p.gait == preset.name
        assert (p.omega_sw, p.stride_length, p.stride_height) == (pytest.approx(omega), s_l, s_h)
        assert (p.beta, p.alpha, p.mu, p.a) == (2.0, 100.0, 1.0, 100.0)
        doc = json.loads(path.read_text())
        assert doc["schema"] == "gaitlab-preset" and doc["version"] == 1
        assert doc["units"]["direction"] == "deg" and doc["units"]["stride_length"] == "m"


def _doc(**changes):
    doc = json.loads(preset_to_json(Preset("t", GaitParams())))
    for key, value in changes.items():
        if value is _DELETE:
            del doc[key]
        else:
            doc[key] = value
    return json.dumps(doc)


_DELETE = object()


@pytest.mark.parametrize(
    "text,needle",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        (_doc(schema="other"), "schema"),
        (_doc(version=99), "newer gaitlab"),
        (_doc(version="1"), "version"),
        (_doc(extra=1), "unknown key 'extra'"),
        (_doc(params=[1]), "params"),
        (_doc(params={"stride_length": 0.06, "bogus": 1}), "bogus"),
        (_doc(params={"stride_length": "long"}), "stride_length"),
        (_doc(params={"beta": 99.0}), "beta"),
        (_doc(units={"direction": "rad"}), "units.direction"),
        (_doc(name="../evil"), "preset name"),
        (_doc(description=5), "description"),
        ('{"schema": "gaitlab-preset", "version": 1, "name": "n", "params": {"beta": NaN}}', "NaN"),
        (b"\xff\xfe", "UTF-8"),
    ],
)
def test_malformed_presets_are_rejected_with_a_clear_message(text, needle):
    with pytest.raises(PresetError, match=needle) as info:
        preset_from_json(text, source="upload.json")
    assert "upload.json" in str(info.value)


def test_missing_keys_take_defaults():
    text = '{"schema": "gaitlab-preset", "version": 1, "name": "short", "params": {"beta": 3}}'
    preset = preset_from_json(text)
    assert preset.params == GaitParams(beta=3.0)


FEEDBACK_GAINS = ("posture_gain", "posture_rate_gain", "heading_gain")


def test_feedback_is_off_in_every_bundled_preset_and_round_trips(tmp_path):
    """The paper's open loop: presets written before the feedback existed load with it off."""
    for path in sorted(bundled_dir("presets").glob("*.json")):
        doc = json.loads(path.read_text())
        assert not set(FEEDBACK_GAINS) & set(doc["params"])  # files without the keys ...
        p = load_preset(path).params
        assert all(getattr(p, k) == 0.0 for k in FEEDBACK_GAINS)  # ... mean "off"
        assert not p.posture_feedback and not p.heading_feedback
    on = GaitParams(posture_gain=0.5, posture_rate_gain=0.025, heading_gain=5.0)
    save_preset(tmp_path / "on.json", Preset("on", on))
    doc = json.loads((tmp_path / "on.json").read_text())
    assert doc["params"]["posture_max_angle"] == 15.0  # shown in degrees, shortest form
    assert doc["units"]["heading_max_rate"] == "deg/s"
    assert load_preset(tmp_path / "on.json").params == on
    assert on.posture_feedback and on.heading_feedback


def test_feedback_gains_are_ordinary_parameters():
    assert parse_assignment("heading_max_rate=45") == ("heading_max_rate", math.radians(45))
    assert parse_assignment("posture_gain=0.8") == ("posture_gain", 0.8)
    with pytest.raises(ParameterError, match=r"posture_max_angle: 40 deg is outside"):
        parse_assignment("posture_max_angle=40")
    with pytest.raises(ParameterError, match="posture_gain"):
        GaitParams(posture_gain=-0.1)


def test_missing_file_and_directory_errors(tmp_path):
    with pytest.raises(PresetError, match="no such preset"):
        load_preset(tmp_path / "none.json")
    with pytest.raises(PresetError, match="cannot read"):
        load_preset(tmp_path)


def test_save_is_atomic_and_never_overwrites_silently(tmp_path, monkeypatch):
    path = tmp_path / "mine.json"
    save_preset(path, Preset("mine", GaitParams(beta=1.5)))
    original = path.read_bytes()
    with pytest.raises(PresetExistsError):
        save_preset(path, Preset("mine", GaitParams(beta=3.0)))
    assert path.read_bytes() == original

    def crash(*_args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(PresetError, match="No space"):
        save_preset(path, Preset("mine", GaitParams(beta=3.0)), overwrite=True)
    monkeypatch.undo()
    assert path.read_bytes() == original
    assert [p.name for p in tmp_path.iterdir()] == ["mine.json"]  # no temp file left behind


def test_library_keeps_user_presets_apart_from_bundled_ones(tmp_path):
    lib = PresetLibrary(user_dir=tmp_path / "user")
    with pytest.raises(PresetError, match="bundled"):
        lib.save(Preset("trot", GaitParams()))
    lib.save(Preset("my_trot", GaitParams(stride_length=0.08), "longer"))
    assert lib.names()[-1] == "my_trot" and not lib.is_bundled("my_trot")
    assert lib.load("my_trot").params.stride_length == 0.08
    with pytest.raises(PresetExistsError):
        lib.save(Preset("my_trot", GaitParams()))
    lib.save(Preset("my_trot", GaitParams()), overwrite=True)
    assert lib.load("my_trot").params == GaitParams()
    with pytest.raises(PresetError, match="unknown preset 'nope'"):
        lib.load("nope")
    assert lib.resolve(str(tmp_path / "user" / "my_trot.json")).name == "my_trot"
