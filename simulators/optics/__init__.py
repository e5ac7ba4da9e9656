"""Optical cell simulator: stereo laser-stripe images of glue beads with exact ground truth.

Public API (contract 2 of the team brief; keep these names working):

- ``render_random_section(seed, *, glue=None, bead_present=None, config=None) -> RenderedPair``
- ``write_dataset(out_dir, count, seed, *, glue=None, config=None) -> Path`` (NNNN_L.png, NNNN_R.png,
  NNNN.json, stereo.yaml) and ``read_dataset(dir) -> Iterator[(left, right, truth)]``
- ``render_pair_at(world, cam2base, rig=None, rng=None, *, effects=None, laser_on=True,
  ambient_fullwell=None) -> RenderedPair`` for the simulated cell (and calibration boards)
- ``renderer_for(world, rig, effects=None, seed=0)`` -> ``render(cam2base, trigger_id, *, laser_on,
  laser_power, exposure_scale)`` for the virtual camera (noise fixed per trigger).
- ``aim_cam2base(part, s_mm, rig)`` / ``aim_tcp2base(...)``: the pose that puts the laser across a seam
  section (a recipe waypoint); ``simulators.world.demo_cell_world()`` is the simulated cell's scene.
- ``RenderedPair`` (``.left``, ``.right`` uint8 mono, ``.truth`` DESIGN.md 6 dict, ``.stereo``), ``Rig``,
  ``RigSpec``, ``default_rig()``, ``build_rig()``, ``Effects``, ``SectionConfig``.
"""

from simulators.optics.aim import aim_cam2base, aim_tcp2base
from simulators.optics.dataset import (
    SectionConfig,
    head_pose_at,
    pair_seed,
    random_section_scene,
    read_dataset,
    render_random_section,
    write_dataset,
)
from simulators.optics.effects import GLUE_OPTICS, Effects, GlueOptics
from simulators.optics.render import TRUTH_KEYS, BoardView, RenderedPair, render_pair_at, renderer_for
from simulators.optics.rig import Rig, RigSpec, build_rig, default_rig, load_rig_spec, write_cell_files

__all__ = [
    "GLUE_OPTICS",
    "TRUTH_KEYS",
    "BoardView",
    "Effects",
    "GlueOptics",
    "RenderedPair",
    "Rig",
    "RigSpec",
    "SectionConfig",
    "aim_cam2base",
    "aim_tcp2base",
    "build_rig",
    "default_rig",
    "head_pose_at",
    "load_rig_spec",
    "pair_seed",
    "random_section_scene",
    "read_dataset",
    "render_pair_at",
    "render_random_section",
    "renderer_for",
    "write_cell_files",
    "write_dataset",
]
