"""Traversability grids (paper section IV.A, Fig. 10): split-and-merge lines per scan,
segment slope and roughness, sub-grid worlds anchored to SAM poses, merged and shared maps."""

from ._split_merge import (
    Segments as Segments,
    SplitMergeConfig as SplitMergeConfig,
    split_and_merge as split_and_merge,
    split_and_merge_batch as split_and_merge_batch,
)
