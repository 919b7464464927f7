"""Traversability grids (paper section IV.A, Fig. 10): scans to 3D points with the full
pose, split-and-merge lines with slope and roughness, sub-grid worlds anchored to SAM
poses (layers Traversability, Z, Features), merged maps and maps shared between vehicles,
and their evaluation (observed cells, cell metrics, split-and-merge throughput)."""

from ._classify import (
    CLASS_NAMES as CLASS_NAMES,
    OBSTACLE as OBSTACLE,
    ROUGH as ROUGH,
    TRAVERSABLE as TRAVERSABLE,
    UNKNOWN as UNKNOWN,
    TraversabilityConfig as TraversabilityConfig,
    classify_segments as classify_segments,
    label_points as label_points,
    label_scan as label_scan,
    label_scans as label_scans,
)
from ._evaluation import (
    anchor_shift as anchor_shift,
    map_metrics as map_metrics,
    observed_cells as observed_cells,
    split_merge_rate as split_merge_rate,
)
from ._maps import (
    MapSpec as MapSpec,
    TraversabilityMap as TraversabilityMap,
    anchor_poses as anchor_poses,
    anchors_in_frame as anchors_in_frame,
    cell_agreement as cell_agreement,
    merge_subgrids as merge_subgrids,
)
from ._pipeline import scans_to_subgrids as scans_to_subgrids
from ._points import (
    LaserMount as LaserMount,
    beam_rays as beam_rays,
    body_rotation as body_rotation,
    cross_section as cross_section,
    full_pose as full_pose,
    pitch_rotation as pitch_rotation,
    scan_points as scan_points,
)
from ._split_merge import (
    Segments as Segments,
    SplitMergeConfig as SplitMergeConfig,
    split_and_merge as split_and_merge,
    split_and_merge_batch as split_and_merge_batch,
)
from ._subgrid import (
    GridSpec as GridSpec,
    SubGrids as SubGrids,
    assign_subgrids as assign_subgrids,
    build_subgrids as build_subgrids,
    empty_subgrids as empty_subgrids,
    insert_points as insert_points,
    se2_between as se2_between,
    se2_compose as se2_compose,
    subgrid_layers as subgrid_layers,
    traversability as traversability,
)

__all__ = [
    "CLASS_NAMES",
    "OBSTACLE",
    "ROUGH",
    "TRAVERSABLE",
    "UNKNOWN",
    "TraversabilityConfig",
    "classify_segments",
    "label_points",
    "label_scan",
    "label_scans",
    "map_metrics",
    "anchor_shift",
    "observed_cells",
    "split_merge_rate",
    "MapSpec",
    "TraversabilityMap",
    "anchor_poses",
    "anchors_in_frame",
    "cell_agreement",
    "merge_subgrids",
    "scans_to_subgrids",
    "LaserMount",
    "beam_rays",
    "body_rotation",
    "cross_section",
    "full_pose",
    "pitch_rotation",
    "scan_points",
    "Segments",
    "SplitMergeConfig",
    "split_and_merge",
    "split_and_merge_batch",
    "GridSpec",
    "SubGrids",
    "assign_subgrids",
    "build_subgrids",
    "empty_subgrids",
    "insert_points",
    "se2_between",
    "se2_compose",
    "subgrid_layers",
    "traversability",
]
