description: >-
  The paper's method as rectified triplets (left, centre, right) for triplet losses (NeRF-Supervised
  Stereo, Tosi et al. CVPR 2023; DMS, arXiv 2508.13091): the source image is the centre view, with a
  view at baseline -1.0 to its left and the right view at 1.0, both at the drawn scale s and filled
  from the one background image (docs/synthesis.md, "Many views"; `mfsgen export --format triplet`).
extends: mfs
settings:
  synthesis: {views: [-1.0, 1.0]}
