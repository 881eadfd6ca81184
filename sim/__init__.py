"""The synthetic twin (docs/twin.md): scenes of a span with hazards in them, rendered with a numpy
z-buffer rasteriser into recordings (docs/recording.md) with exact depth, masks and truth.

Modules: mesh (primitives), raster (rasteriser), scene (static site scene), actors (articulated
hazards), truth (boxes, key points, clearance), variation (conditions), scenario (scenario files),
twin (frame renderer and recording output), preview (contact sheets), dataset (training sets),
cli (`towerwatch sim`), bench (render speed), recording (the recording format reader/writer).
"""
