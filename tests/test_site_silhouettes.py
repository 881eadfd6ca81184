"""The site's own towers are known in pixels: a detection that is one is not a hazard."""
from __future__ import annotations

import numpy as np

from pipeline.camera import Camera
from pipeline.site import load_site_text
from pipeline.site_silhouettes import SiteStructureFilter, tower_silhouettes

from conftest import CONFIG_DIR


class _At640:
    """The 220 kV example site with its camera scaled to the twin's 640x360 frames."""

    def __init__(self):
        path = CONFIG_DIR / "sites" / "span_220kv.toml"
        site = load_site_text(path.read_text(), str(path))
        self.towers = site.towers
        self.camera = Camera(site.camera.intrinsics.scaled(640, 360), site.camera.pose)


def site220():
    return _At640()


def test_the_tower_carrying_the_camera_fills_the_left_of_the_view():
    site = site220()
    sil = {s.tower_id: s for s in tower_silhouettes(site, site.camera)}
    assert set(sil) == {"T7", "T8"}
    ys, xs = np.nonzero(sil["T7"].mask)
    assert xs.min() == 0 and ys.max() == site.camera.size[1] - 1   # cut by the image border
    assert sil["T8"].area < sil["T7"].area / 10                     # 380 m away


def test_a_tower_sized_machine_box_on_the_tower_is_the_tower_and_a_machine_in_front_is_not():
    site = site220()
    f = SiteStructureFilter(site, site.camera)
    assert f.tower_of((0.0, 30.0, 100.0, 355.0), "machine") == "T7"
    assert f.tower_of((0.0, 26.0, 145.0, 350.0), "machine") == "T7"   # with the cross-arms
    # a crane's box standing in front of the lower tower body: small share of the tower
    assert f.tower_of((0.0, 250.0, 60.0, 355.0), "machine") is None
    # a person or a car never stands in for a tower
    assert f.tower_of((0.0, 30.0, 100.0, 355.0), "person") is None
    # the far tower: a box around it is the tower, a crane box beside it is not
    s8 = next(s for s in f.silhouettes if s.tower_id == "T8")
    ys, xs = np.nonzero(s8.mask)
    box8 = (xs.min() - 1.0, ys.min() - 1.0, xs.max() + 2.0, ys.max() + 2.0)
    assert f.tower_of(box8, "machine") == "T8"
    assert f.tower_of((box8[2] + 5, box8[1], box8[2] + 60, box8[3]), "machine") is None


def test_perception_reports_a_site_tower_detection_instead_of_measuring_it(tmp_path):
    """A detector that calls the camera's own tower a tower crane: the unit reports the
    suppression and raises nothing; a real crane beside it is still measured."""
    from firmware_host.unit.models_loader import load_hazard_classes
    from pipeline.frame import Frame
    from pipeline.perception import Perception

    class Fake:
        capped = 0

        def detect(self, image):
            from types import SimpleNamespace as D
            return [D(box=(0.0, 30.0, 100.0, 355.0), class_name="tower_crane", hazard="machine", score=0.4,
                      height_m=None, height_log_sigma=None),
                    D(box=(300.0, 200.0, 340.0, 230.0), class_name="mobile_crane", hazard="machine", score=0.8,
                      height_m=None, height_log_sigma=None)]

    path = CONFIG_DIR / "sites" / "span_220kv.toml"
    site = load_site_text(path.read_text(), str(path))
    p = Perception(site, (640, 360), load_hazard_classes(), detector=Fake())
    r = p.process(Frame(seq=1, t_capture=0.0, image=np.zeros((360, 640, 3), np.uint8)))
    assert [s["site_tower"] for s in r.suppressed] == ["T7"]
    assert [o.detection.class_name for o in r.objects] == ["mobile_crane"]
    assert r.as_dict()["suppressed"][0]["class"] == "tower_crane"
