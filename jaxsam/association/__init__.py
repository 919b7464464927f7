"""Data association for C-SAM (the paper's open problem, section III.D).

- :mod:`.robust`: robust kernels (Huber, Cauchy, Geman-McClure) for any factor group
  (``robust=`` keyword of the factor constructors).
- :mod:`.consistency`: pairwise consistency and the exact maximum consistent set (PCM).
- :mod:`.rendezvous`: mutual-observation check, anchors implied by mutual pairs, PCM
  consistency of rendezvous, gating against the aligned estimate.
- :mod:`.jcbb`: nearest neighbour with gating and JCBB (Neira & Tardos 2001).
- :mod:`.pipeline`: sub-maps from unlabelled detections, rendezvous validation, alignment,
  cross-sub-map association, merging and re-solving, evaluation.
"""

from .consistency import consistency_matrix, maximum_clique, maximum_consistent_set
from .jcbb import Association, individual_compatibility, jcbb, joint_nis, nearest_neighbour
from .pipeline import (AssociationResult, SubMap, associate_two_vehicles, build_submap, evaluate,
                       oracle_two_vehicles, submap_from_assignment)
from .rendezvous import mutual_pairs, pair_anchors, pairwise_rendezvous_consistency, rendezvous_innovations
from .robust import Cauchy, GemanMcClure, Huber, RobustKernel

__all__ = [
    "RobustKernel", "Huber", "Cauchy", "GemanMcClure",
    "consistency_matrix", "maximum_clique", "maximum_consistent_set",
    "Association", "individual_compatibility", "joint_nis", "nearest_neighbour", "jcbb",
    "mutual_pairs", "pair_anchors", "pairwise_rendezvous_consistency", "rendezvous_innovations",
    "SubMap", "AssociationResult", "build_submap", "submap_from_assignment", "associate_two_vehicles",
    "oracle_two_vehicles", "evaluate",
]
