"""World generation config (section ``world``): sizes of the SYN benchmark and its imperfections."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..errors import ConfigError


@dataclass
class WorldConfig:
    seed: int = 0  # generator seed (same seed and config -> same bytes)
    # ---- houses and splits
    train_houses: int = 16  # houses of train and val_seen
    val_unseen_houses: int = 4  # houses only in val_unseen
    test_houses: int = 4  # houses only in test
    two_floor_prob: float = 0.5  # chance a house has an upper floor (joined by stairs)
    rooms_per_floor_min: int = 5  # rooms drawn per floor, lower bound (stairs included)
    rooms_per_floor_max: int = 9  # rooms drawn per floor, upper bound
    max_room_cells: int = 4  # largest room in grid cells (one viewpoint per cell)
    # ---- geometry
    cell_m: float = 2.0  # grid cell size = spacing of viewpoints in metres
    jitter_m: float = 0.25  # std of the viewpoint offset from its cell centre (clipped at 2 std)
    camera_height_m: float = 1.5  # camera height above the floor (the connectivity "height")
    floor_height_m: float = 3.0  # vertical distance between floors
    extra_door_prob: float = 0.35  # base chance of a door between two rooms sharing a wall (times a type prior)
    diagonal_edge_prob: float = 0.9  # chance of a diagonal edge across a 2x2 block of one room
    door_fan_prob: float = 0.5  # chance of an extra door edge from a door viewpoint to a cell beside the facing one
    skip_edge_prob: float = 0.6  # chance of an edge between viewpoints two cells apart in one room
    excluded_vp_prob: float = 0.5  # chance a house has 1-3 non-included viewpoints (as real scans)
    # ---- objects and views
    objects_per_room_min: int = 2  # objects per room, lower bound (before the per-cell bonus)
    objects_per_room_max: int = 4  # objects per room, upper bound (before the per-cell bonus)
    objects_per_extra_cell: float = 0.5  # extra objects per room cell beyond the first
    door_cone_deg: float = 35.0  # half-angle of what a viewpoint at a door sees of the next room
    see_through_doors_from_afar: bool = False  # viewpoints away from a door also glimpse the next room (narrow cone)
    max_view_m: float = 9.0  # objects farther than this are not visible
    min_box_px: int = 6  # a box narrower or lower than this (after clipping) is not visible
    # ---- paths and instructions
    train_paths_per_house: int = 30  # train paths per train house
    val_seen_paths_per_house: int = 4  # val_seen paths per train house (start/goal pairs not in train)
    val_unseen_paths_per_house: int = 25  # paths per val_unseen house
    test_paths_per_house: int = 25  # paths per test house
    instructions_per_path: int = 3  # instructions per path (R2R: 3)
    min_hops: int = 4  # shortest-path length in edges, lower bound
    max_hops: int = 6  # shortest-path length in edges, upper bound
    min_path_m: float = 5.0  # shortest-path length in metres, lower bound
    min_segments: int = 3  # sub-instructions per instruction, lower bound
    max_segments: int = 6  # sub-instructions per instruction, upper bound
    landmark_prob: float = 0.6  # chance a walking segment mentions a landmark it passes (mean over speaker styles)
    # ---- captioner imperfections (documented rates)
    caption_miss_small_rate: float = 0.10  # a small object (box area < caption_small_px) is missed by the captioner
    caption_small_px: int = 6400  # box area in pixels under which an object counts as small (80x80)
    caption_room_error_rate: float = 0.05  # a view's global caption names a wrong (confusable) room type
    caption_hallucination_rate: float = 0.03  # a view gets one dense caption of an object that is not there
    caption_attribute_prob: float = 0.6  # a caption names an object's attribute ("red sofa" vs "sofa")
    max_dense_caps: int = 5  # dense captions per view, at most (largest boxes first)

    def validate(self) -> WorldConfig:
        """Raise ConfigError (one line naming the key) on an impossible setting; return self."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v < 0:
                raise ConfigError(f"world.{f.name}: must be >= 0, got {v}")
            if (f.name.endswith("_prob") or f.name.endswith("_rate")) and v > 1:
                raise ConfigError(f"world.{f.name}: must be a probability in [0, 1], got {v}")
        for lo, hi in (
            ("rooms_per_floor_min", "rooms_per_floor_max"),
            ("objects_per_room_min", "objects_per_room_max"),
            ("min_hops", "max_hops"),
            ("min_segments", "max_segments"),
        ):
            if getattr(self, lo) > getattr(self, hi):
                raise ConfigError(f"world.{lo}: {getattr(self, lo)} is above world.{hi} = {getattr(self, hi)}")
        for key, least in (
            ("train_houses", 1),
            ("val_unseen_houses", 1),
            ("rooms_per_floor_min", 4),
            ("max_room_cells", 2),
            ("min_hops", 1),
            ("instructions_per_path", 1),
            ("min_segments", 1),
            ("max_dense_caps", 1),
        ):
            if getattr(self, key) < least:
                raise ConfigError(f"world.{key}: must be >= {least}, got {getattr(self, key)}")
        for key in ("cell_m", "camera_height_m", "floor_height_m", "max_view_m"):
            if getattr(self, key) <= 0:
                raise ConfigError(f"world.{key}: must be > 0, got {getattr(self, key)}")
        return self
