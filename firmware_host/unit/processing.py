"""The unit's per-frame step (pipeline/unit.py) built from its config and files: models, the
clearance table and the class table. Replay, eval, bench and `run` share it, so all four
measure the same code."""
from __future__ import annotations

from pathlib import Path

from comms.config_store import load_clearance_file
from pipeline.alarm_policy import AlarmPolicy
from pipeline.clearance import ClearanceTable, thresholds_for
from pipeline.events import EventSequence
from pipeline.perception import Perception, PerceptionSettings
from pipeline.site import Site
from pipeline.unit import UnitStep
from pipeline.unit_config import AlarmSection, ModelsSection

from .models_loader import Models, load_depth, load_detector, load_edge, load_hazard_classes, load_ppcdo


def load_models(section: ModelsSection, resolve, *, detector: str | None = None,
                depth: str | None = None, ppcdo: str | None = None, edge: str | None = None,
                use_config: bool = True) -> Models:
    """Runners from explicit manifest paths, else (``use_config``) from the unit config's."""
    def pick(explicit: str | None, configured: str) -> Path | None:
        if explicit:
            return Path(explicit)
        if use_config and configured:
            return resolve(configured)
        return None

    models = Models()
    threads = section.intra_op_threads
    if (p := pick(detector, section.detector)) is not None:
        models.detector = load_detector(p, threads, section.score_threshold,
                                        max_objects=section.max_objects)
    if (p := pick(depth, section.depth)) is not None:
        models.depth = load_depth(p, threads)
    if (p := pick(ppcdo, section.ppcdo)) is not None:
        models.ppcdo = load_ppcdo(p, threads)
    if (p := pick(edge, section.edge)) is not None:
        models.edge = load_edge(p, threads)
    return models


class UnitProcessor(UnitStep):
    """The unit's per-frame step (pipeline.unit.UnitStep) built from its config: the class table
    with the detector manifest's classes, the clearance table and the models."""

    def __init__(self, site: Site, frame_size: tuple[int, int], alarm: AlarmSection, models: Models, *,
                 sequence: EventSequence | None = None, table: ClearanceTable | None = None,
                 oracle_boxes: bool = False, oracle_depth: bool = False, wire_watch: bool = True,
                 slewing_plane: bool = False):
        self.site = site
        self.models = models
        self.table = table or load_clearance_file()
        classes = load_hazard_classes(detector=models.detector)
        perception = Perception(site, frame_size, classes, detector=models.detector,
                                depth_model=models.depth, ppcdo=models.ppcdo, edge=models.edge,
                                settings=PerceptionSettings(k_sigma=alarm.k_sigma, wire_watch=wire_watch,
                                                            slewing_plane=slewing_plane))
        policy = AlarmPolicy(lambda a, c: thresholds_for(a, self.table, site.voltage_kv, c), alarm,
                             sequence or EventSequence(1), site.site_id, site.unit_id)
        super().__init__(perception, policy, classes, oracle_boxes=oracle_boxes, oracle_depth=oracle_depth)
