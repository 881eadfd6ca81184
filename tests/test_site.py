"""Site file: the bundled spans load, and every bad field is reported by its key path."""
from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from pipeline.schema import ConfigError
from pipeline.site import load_site_text, site_from_dict

from conftest import SITES_DIR

SITE_FILES = sorted(SITES_DIR.glob("*.toml"))
BASE = tomllib.loads((SITES_DIR / "span_110kv.toml").read_text())


def site_leaves(data, prefix=""):
    """(path as the loader names it, container, key) for every scalar/vector leaf."""
    for key, value in data.items():
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict):
            yield from site_leaves(value, path)
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for i, item in enumerate(value):
                yield from site_leaves(item, f"{path}[{i}]")
        else:
            yield path, data, key


def mutated(path: str, value=None, delete=False) -> dict:
    data = copy.deepcopy(BASE)
    for p, container, key in site_leaves(data):
        if p == path:
            if delete:
                del container[key]
            else:
                container[key] = value
            return data
    raise KeyError(path)


def errors(data: dict) -> str:
    with pytest.raises(ConfigError) as exc:
        site_from_dict(data, "site.toml")
    return str(exc.value)


@pytest.mark.parametrize("path", SITE_FILES, ids=lambda p: p.name)
def test_bundled_sites_load(path):
    site = load_site_text(path.read_text(), str(path))
    assert site.voltage_kv in (110, 220)
    assert len(site.towers) == 2 and len(site.conductors) >= 4
    assert not site.warnings
    span = np.hypot(*(site.towers[1].position[:2] - np.asarray(site.towers[0].position[:2])))
    assert 250 <= span <= 400
    for c in site.conductors:
        assert 3.0 <= c.curve.sag <= 15.0
        assert c.c_min < c.curve.C < c.c_max
    # the camera sees every tower it is not mounted on, and the mid-span of every wire
    cam = site.camera
    for t in site.towers:
        if np.hypot(*(cam.pose.centre[:2] - t.position[:2])) < 15:
            continue
        uv, z = cam.project(np.array([[*t.position[:2], t.position[2] + t.height]]))
        assert z[0] > 0 and cam.in_image(uv)[0], f"{t.id} top not in view"
    for c in site.conductors:
        uv, z = cam.project(c.curve.points(np.array([c.curve.span / 2])))
        assert z[0] > 0 and cam.in_image(uv)[0], f"{c.id} mid-span not in view"


def test_example_error_message():
    text = errors(mutated("towers[1].height", -3))
    assert "towers[1].height: expected a positive number of metres, got -3" in text


REQUIRED = ["site_id", "unit_id", "voltage_kv", "camera.width", "camera.height", "camera.fx",
            "camera.fy", "camera.cx", "camera.cy", "camera.pose.position", "camera.pose.yaw_deg",
            "camera.pose.pitch_deg", "towers[0].id", "towers[0].position", "towers[1].height",
            "conductors[0].id", "conductors[1].from", "conductors[2].to"]


@pytest.mark.parametrize("path", REQUIRED)
def test_missing_required_key_is_named(path):
    text = errors(mutated(path, delete=True))
    assert f"{path}: required key is missing" in text, text


def test_missing_sag_and_c_is_named():
    text = errors(mutated("conductors[0].sag_m", delete=True))
    assert "conductors[0].sag_m: give exactly one of sag_m" in text


def wrong_type(value):
    if isinstance(value, bool):
        return "yes"
    if isinstance(value, (int, float)):
        return "high"
    if isinstance(value, str):
        return 7
    if isinstance(value, list):
        return "list"
    raise AssertionError(value)


LEAVES = [p for p, _, _ in site_leaves(BASE)]


@pytest.mark.parametrize("path", LEAVES)
def test_every_wrong_type_is_named(path):
    original = next(c[k] for p, c, k in site_leaves(BASE) if p == path)
    text = errors(mutated(path, wrong_type(original)))
    assert f"{path}:" in text, text


@pytest.mark.parametrize("path,value", [
    ("voltage_kv", 0), ("voltage_kv", 5000), ("camera.width", 3), ("camera.fx", -10),
    ("camera.cx", 5000.0), ("camera.distortion", [0.1, 0.2, 0.3]), ("camera.pose.pitch_deg", 120),
    ("camera.pose.position", [1.0, 2.0]), ("ground.normal", [1.0, 0.0, 0.0]),
    ("ground.type", "sphere"), ("towers[0].height", 0), ("towers[0].base_width", -1),
    ("conductors[0].sag_m", 400.0), ("conductors[0].sag_m", -2.0),
    ("conductors[0].to", [-4.2, 0.3, 20.1]), ("conductors[3].kind", "neutral"),
    ("conductors[0].sag_envelope_m", [-1.0, 9.0]), ("keepouts[0].z", [3.0, 0.0]),
    ("keepouts[0].footprint", [[0.0, 0.0], [1.0, 1.0]]),
])
def test_out_of_range_values_are_named(path, value):
    assert f"{path}:" in errors(mutated(path, value))


def test_duplicate_ids_and_unknown_keys():
    data = copy.deepcopy(BASE)
    data["towers"][1]["id"] = "T1"
    data["conductors"][0]["sagg"] = 3.0
    text = errors(data)
    assert "towers[1].id: duplicate id 'T1'" in text
    assert "conductors[0].sagg: unknown key" in text


def test_every_problem_reported_in_one_error():
    data = copy.deepcopy(BASE)
    data["towers"][0]["height"] = -1
    data["camera"]["fx"] = "wide"
    del data["unit_id"]
    exc = pytest.raises(ConfigError, site_from_dict, data).value
    assert len(exc.problems) == 3


def test_not_toml_is_a_config_error():
    with pytest.raises(ConfigError, match="x.toml: not valid TOML"):
        load_site_text("site_id = ", "x.toml")


def test_catenary_c_and_envelope_from_c():
    data = copy.deepcopy(BASE)
    c = data["conductors"][0]
    del c["sag_m"], c["sag_envelope_m"]
    c["catenary_c"] = 1500.0
    c["catenary_c_envelope"] = [1200.0, 1900.0]
    site = site_from_dict(data)
    a = site.conductor("A")
    assert a.curve.C == 1500.0 and (a.c_min, a.c_max) == (1200.0, 1900.0)


def test_envelope_worst_case_used_for_distance():
    """A point under mid-span: distance is to the most-sagged curve of the envelope."""
    site = site_from_dict(BASE)
    a = site.conductor("A")
    mid = a.curve.points(np.array([a.curve.span / 2]))[0]
    probe = mid - np.array([0, 0, 6.0])
    d = site.distances.query(probe[None]).by_id("A").distance
    from pipeline.catenary import Catenary
    loosest = Catenary(a.p1, a.p2, a.c_min)
    lowest_mid = loosest.points(np.array([loosest.span / 2]))[0]
    assert d == pytest.approx(np.linalg.norm(lowest_mid - probe), abs=0.02)
    assert d < 6.0 - 1.0  # the nominal curve would say 6 m


def test_no_envelope_warns():
    data = copy.deepcopy(BASE)
    del data["conductors"][0]["sag_envelope_m"]
    site = site_from_dict(data)
    assert any("conductors[0]" in w and "envelope" in w for w in site.warnings)


def test_heightmap_site_ground():
    site = load_site_text((SITES_DIR / "span_220kv.toml").read_text())
    assert site.ground.kind == "heightmap"
    assert site.ground.height(np.array([0.0]), np.array([0.0]))[0] == pytest.approx(0.5)


def test_point_inside_the_envelope_sheet_is_measured_exactly():
    """Between two sampled curves the distance is the offset from the sheet, not the gap."""
    site = site_from_dict(BASE)
    a = site.conductor("A")
    loose, tight = a.envelope_extremes()
    s = np.array([a.curve.span * 0.4])
    z_mid = 0.5 * (loose.z_at(s)[0] + tight.z_at(s)[0])
    on_sheet = np.array([[a.p1[0], a.p1[1] + s[0], z_mid]])
    assert site.distances.query(on_sheet).by_id("A").distance == pytest.approx(0.0, abs=1e-9)
    beside = on_sheet + np.array([[-0.3, 0.0, 0.0]])  # 0.3 m west of phase A, away from B
    assert site.distances.query(beside).by_id("A").distance == pytest.approx(0.3, abs=1e-6)


@pytest.mark.parametrize("bad", ["demo 110", "a/b", "x*", "@admin"])
def test_ids_must_be_zenoh_key_segments(bad):
    assert "site_id:" in errors({**copy.deepcopy(BASE), "site_id": bad})
